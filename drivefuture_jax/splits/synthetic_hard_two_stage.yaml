# Synthetic world, two-stage hard split (mirrors navhard_two_stage): stage-1 logs in
# navsim_logs/synthetic_hard, stage-2 scenes in $OPENSCENE_DATA_ROOT/synthetic_hard_two_stage.
# The generator writes the token lists and reactive_all_mapping in NAVSIM's format under
# $OPENSCENE_DATA_ROOT/splits/ (laid out as NAVSIM's train_test_split folder).
name: synthetic_hard_two_stage
data_split: synthetic_hard
two_stage_folder: synthetic_hard_two_stage
scene_filter_file: ${OPENSCENE_DATA_ROOT}/splits/scene_filter/synthetic_hard_two_stage.yaml
train_test_split_file: ${OPENSCENE_DATA_ROOT}/splits/synthetic_hard_two_stage.yaml
