# NAVSIM navtrain: the training scenes, from OpenScene trainval. Token and log lists are read from
# $NAVSIM_DEVKIT_ROOT/navsim/planning/script/config/common/train_test_split/scene_filter/navtrain.yaml
name: navtrain
data_split: trainval
navsim_split: navtrain
