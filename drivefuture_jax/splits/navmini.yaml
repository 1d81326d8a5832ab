# NAVSIM navmini: a small split of OpenScene mini for quick checks.
# Token and log lists are read from NAVSIM's scene_filter/navmini.yaml in $NAVSIM_DEVKIT_ROOT.
name: navmini
data_split: mini
navsim_split: navmini
