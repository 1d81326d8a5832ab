"""Trajectories to score on the synthetic world of conftest.py's `world` fixture."""

import numpy as np

from drivefuture_jax.metrics.pdm.toy_scene import constant_velocity_poses


def scene_predictions(loader, kind="human"):
  """Human future where the scene has 8 future frames, else (and for "cv") constant velocity."""
  out = {}
  for t in loader.tokens:
    scene = loader.get_scene(t)
    speed = float(np.hypot(*scene.current_frame.ego_velocity))
    future = len(scene.frames) - scene.metadata.num_history_frames
    if kind == "human" and future >= 8:
      out[t] = scene.future_trajectory(8)
    else:
      out[t] = constant_velocity_poses(speed)
  return out
