# NAVSIM navhard two-stage (EPDMS): stage-1 scenes from OpenScene test, stage-2 synthetic scenes
# from $OPENSCENE_DATA_ROOT/navhard_two_stage. Token lists and reactive_all_mapping are read from
# NAVSIM's train_test_split/navhard_two_stage.yaml and scene_filter/navhard_two_stage.yaml.
name: navhard_two_stage
data_split: test
navsim_split: navhard_two_stage
two_stage_folder: navhard_two_stage
