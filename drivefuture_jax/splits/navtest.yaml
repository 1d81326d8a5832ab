# NAVSIM navtest (NAVSIM-v1 PDMS and NAVSIM-v2 EPDMS use the same filter), from OpenScene test.
# Token and log lists are read from NAVSIM's scene_filter/navtest.yaml in $NAVSIM_DEVKIT_ROOT.
name: navtest
data_split: test
navsim_split: navtest
