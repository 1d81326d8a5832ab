"""The learned trajectory scorer (GTRS-Dense) that picks one of the planner's proposals.

vocab.py builds the trajectory vocabulary (k-means of a split's human trajectories), targets.py
scores every vocabulary entry in every scene with the PDM scorer (the training targets), model.py
is the scorer network, loss.py its loss, select.py the selection rule used at inference and
training.py a pure train step and a small loop. Nothing here reads a config: the run layer
(`drivefuture_jax.runs.scorer`) turns `config.scorer.*` into these modules' dataclasses.

Shapes by name: B scenes, K candidates (V vocabulary entries, P proposals), T10 = 40 poses at
10 Hz, T2 = 8 poses at 2 Hz, N scene tokens, D width.
"""

METRICS = (
  "no_at_fault_collisions",
  "drivable_area_compliance",
  "driving_direction_compliance",
  "time_to_collision_within_bound",
  "ego_progress",
  "lane_keeping",
  "traffic_light_compliance",
)
"""The PDM sub-metrics the scorer predicts (NC, DAC, DDC, TTC, EP, LK, TL), NAVSIM's names."""

THREE_VALUED = ("no_at_fault_collisions", "driving_direction_compliance")
"""Sub-metrics with values {0, 0.5, 1}; their targets map 0.5 to 0 (GTRS `three_to_two_classes`)."""

IMITATION = "imitation"
"""Key of the imitation logits."""
