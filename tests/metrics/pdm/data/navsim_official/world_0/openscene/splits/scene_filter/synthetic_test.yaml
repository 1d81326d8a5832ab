_target_: 'navsim.common.dataclasses.SceneFilter'
_convert_: 'all'
num_history_frames: 4
num_future_frames: 10
frame_interval: 1
has_route: true
max_scenes: null
log_names:
- '2031.01.04.11.00.00_syn-00_00003_00040'
tokens: null
