# Synthetic world, training logs ($OPENSCENE_DATA_ROOT/navsim_logs/synthetic_train): every
# overlapping window with a route, as navtrain filters (4 history + 10 future frames, stride 1).
name: synthetic_train
data_split: synthetic_train
scene_filter:
  num_history_frames: 4
  num_future_frames: 10
  frame_interval: 1
  has_route: true
