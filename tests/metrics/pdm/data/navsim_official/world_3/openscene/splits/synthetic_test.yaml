defaults:
- scene_filter: synthetic_test
data_split: 'synthetic_test'
