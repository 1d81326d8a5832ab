defaults:
- scene_filter: synthetic_hard_two_stage
data_split: 'synthetic_hard'
reactive_all_mapping:
- - '10ee95fbce6a0e83'
  - '7e0b58b408889fce'
  - - - 'ccc74dde940ce530f'
      - 'e6ddb19949fe8552d'
