_target_: 'navsim.common.dataclasses.SceneFilter'
_convert_: 'all'
num_history_frames: 4
num_future_frames: 8
frame_interval: 1
has_route: true
max_scenes: null
include_synthetic_scenes: true
log_names:
- '2031.01.05.12.00.00_syn-00_00004_00040'
tokens:
- '38c9abc09e0bffc8'
- '39faffb381c58eda'
- '6c10784c6cb84dd9'
- 'ae3e3e3643ff0020'
- 'ee57a9facf0e21df'
- 'f7d9282967a8f464'
reactive_synthetic_initial_tokens:
- '0790a7125c8695cfe'
- '2312f5761669e7d6a'
- '33a0dae2841669263'
- '3456e6dae5f5e86c2'
- '46aa913a8484e973c'
- '571a28c323895a232'
- '594146cbe4438834a'
- '5f333bde4626cf82a'
- '65d1c2007fc2aded0'
- '844384d01555e09ca'
- '8c59cc24b57dfcee6'
- 'a37cbfaf4866872c0'
- 'a410582c2d9b11018'
- 'ba2f770d8218bd155'
- 'c5b78c4a2539c027c'
- 'cf3fe5f54f5c2b456'
- 'cf93458a63efb03cf'
- 'eb20fea544a176133'
