_target_: 'navsim.common.dataclasses.SceneFilter'
_convert_: 'all'
num_history_frames: 4
num_future_frames: 8
frame_interval: 1
has_route: true
max_scenes: null
include_synthetic_scenes: true
log_names:
- '2031.04.12.09.00.00_syn-03_00011_00023'
tokens:
- '10ee95fbce6a0e83'
- '7e0b58b408889fce'
reactive_synthetic_initial_tokens:
- 'ccc74dde940ce530f'
- 'e6ddb19949fe8552d'
