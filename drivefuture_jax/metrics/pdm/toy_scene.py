"""Hand-built scenes for tests and benchmarks of the PDM scorer.

Road along +x: the ego's route lane y in [-1.75, 1.75], an oncoming lane y in [1.75, 5.25], both
inside one roadblock from x = -50 to x = 250; an intersection polygon and a red-light lane
connector can be added at chosen x ranges (`straight_road_inputs`); IDM vehicles on given paths
and nothing else (`idm_only_cache`, for the reactive traffic alone). Units are metres and seconds.
"""

from __future__ import annotations

import types

import numpy as np
from shapely.geometry import box

from drivefuture_jax.metrics.pdm.cache_builder import AgentFrame, MapPolygon, SceneInputs
from drivefuture_jax.metrics.pdm.reactive import MODE_IDM, _arc

LANE_WIDTH = 3.5


def straight_road_inputs(
  *,
  speed: float = 10.0,
  agents: list[dict] | None = None,
  intersection_x=None,
  red_light_x=None,
  num_frames: int = 11,
  token: str = "0123456789abcdef",
  timestamp_us: int = 0,
  origin_x: float = 0.0,
  human_poses: np.ndarray | None = None,
  lane_speed_limit: float | None = None,
) -> SceneInputs:
  """Builds `SceneInputs` for the straight road with an ego at constant `speed`.

  Args:
    speed: ego speed (m/s); the logged ego drives straight along the lane centre.
    agents: dicts with x, y, heading, length, width, vx, vy, name, track_id, optional
      per-frame motion (x moves by vx per second).
    intersection_x: (x0, x1) of an intersection polygon over the whole road, or None.
    red_light_x: (x0, x1) of a red on-route lane connector in the ego lane, or None.
    num_frames: 2 Hz future frames including the current one.
    origin_x: ego x at t = 0.
    human_poses: optional (num_frames - 1, 3) global future poses replacing the logged ego's.
    lane_speed_limit: speed limit of both lanes for reactive traffic (None: its 10 m/s default).

  Returns:
    The scene inputs (4 history frames, current index 3).
  """
  hist = 3
  t = (np.arange(hist + num_frames) - hist) * 0.5
  ego_poses = np.stack([origin_x + speed * t, np.zeros_like(t), np.zeros_like(t)], -1)
  if human_poses is not None:
    ego_poses[hist + 1 :] = human_poses
  ego_vel = np.tile([speed, 0.0], (len(t), 1))
  ego_acc = np.zeros((len(t), 2))
  frames = []
  for k in range(hist + num_frames):
    tt = t[k]
    rows = agents or []
    b = np.array(
      [
        [
          a["x"] + a.get("vx", 0.0) * tt,
          a["y"] + a.get("vy", 0.0) * tt,
          a.get("heading", 0.0),
          a.get("length", 4.5),
          a.get("width", 2.0),
        ]
        for a in rows
      ]
    ).reshape(-1, 5)
    v = np.array([[a.get("vx", 0.0), a.get("vy", 0.0)] for a in rows]).reshape(-1, 2)
    frames.append(
      AgentFrame(
        boxes=b,
        velocity=v,
        track_ids=np.array([a["track_id"] for a in rows], dtype=str),
        names=np.array([a.get("name", "vehicle") for a in rows], dtype=str),
      )
    )
  polys = [
    MapPolygon("rb_route", "roadblock", box(-50, -1.75, 250, 1.75)),
    MapPolygon("rb_oncoming", "roadblock", box(-50, 1.75, 250, 5.25)),
    MapPolygon("lane_route", "lane", box(-50, -1.75, 250, 1.75), roadblock_id="rb_route"),
    MapPolygon("lane_oncoming", "lane", box(-50, 1.75, 250, 5.25), roadblock_id="rb_oncoming"),
  ]
  if intersection_x is not None:
    polys.append(
      MapPolygon("inter", "intersection", box(intersection_x[0], -1.75, intersection_x[1], 5.25))
    )
  lights = [[] for _ in range(num_frames)]
  if red_light_x is not None:
    polys.append(
      MapPolygon(
        "77",
        "lane_connector",
        box(red_light_x[0], -1.75, red_light_x[1], 1.75),
        roadblock_id="rb_route",
      )
    )
    lights = [[(77, True)] for _ in range(num_frames)]
  centerline = np.stack([np.linspace(-50, 250, 301), np.zeros(301)], -1)
  return SceneInputs(
    token=token,
    log_name="toy_log",
    timestamp_us=timestamp_us,
    ego_poses=ego_poses,
    ego_velocity=ego_vel,
    ego_acceleration=ego_acc,
    current=hist,
    agents=frames,
    map_polygons=polys,
    route_roadblock_ids=frozenset({"rb_route"}),
    traffic_lights=lights,
    centerline=centerline,
    speed_limit=speed,
    lane_paths={
      "lane_route": np.array([[-50.0, 0.0, 0.0], [250.0, 0.0, 0.0]]),
      "lane_oncoming": np.array([[250.0, 3.5, np.pi], [-50.0, 3.5, np.pi]]),
    },
    lane_speed_limits={"lane_route": lane_speed_limit, "lane_oncoming": lane_speed_limit},
  )


def constant_velocity_poses(vx: float, vy: float = 0.0, heading: float = 0.0) -> np.ndarray:
  """(8, 3) local poses at 0.5 s of a straight constant-velocity motion."""
  t = np.arange(1, 9) * 0.5
  return np.stack([vx * t, vy * t, np.full(8, heading)], -1)


def idm_only_cache(token: str, boxes, paths, progress, speed) -> types.SimpleNamespace:
  """A cache-like namespace of IDM vehicles only (no map, no logged agents to replay).

  It holds the fields `reactive.simulate` reads, 41 steps of 0.1 s.

  Args:
    token: its token; boxes: (A, 5) snapped boxes; paths: (A, M, 3) IDM paths;
    progress, speed: (A,) initial progress along the path and speed.
  """
  boxes = np.asarray(boxes, dtype=np.float64)
  a = len(boxes)
  return types.SimpleNamespace(
    token=token,
    idm_mode=np.full(a, MODE_IDM, dtype=np.int8),
    idm_path=np.stack(paths),
    idm_path_length=np.array([_arc(p[:, :2])[-1] for p in paths]),
    idm_progress=np.asarray(progress, dtype=np.float64),
    idm_speed=np.asarray(speed, dtype=np.float64),
    idm_target_velocity=np.full(a, 10.0),
    idm_box=boxes,
    idm_parked=np.zeros(a, dtype=bool),
    agent_boxes=np.broadcast_to(boxes, (41, a, 5)).copy(),
    agent_velocity=np.zeros((41, a, 2)),
    agent_valid_raw=np.ones((41, a), dtype=bool),
  )
