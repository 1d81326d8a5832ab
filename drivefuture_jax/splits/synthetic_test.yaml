# Synthetic world, test logs ($OPENSCENE_DATA_ROOT/navsim_logs/synthetic_test), filtered as
# navtest (4 history + 10 future frames, stride 1, route required).
name: synthetic_test
data_split: synthetic_test
scene_filter:
  num_history_frames: 4
  num_future_frames: 10
  frame_interval: 1
  has_route: true
