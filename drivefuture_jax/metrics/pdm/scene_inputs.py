"""Adapter from the NAVSIM readers (`Scene`, `NuplanMap`) to the metric-cache builder's inputs.

Collects what NAVSIM's `MetricCacheProcessor` and PDM-Closed read: ego poses and dynamics of the
scene's frames, every frame's boxes in global coordinates, the drivable map around the ego
(`PDMDrivableMap.from_simulation`: roadblocks, the lanes of roadblocks, the lane connectors of
roadblock connectors, intersections and car parks within 100 m of the box centre), the corrected
route and its centerline (`route.route_info`), and the traffic lights from the current frame on.

Shapes: F frames, N objects per frame.
"""

from __future__ import annotations

import numpy as np

from drivefuture_jax import geometry
from drivefuture_jax.data.maps import NuplanMap
from drivefuture_jax.data.scenes import Scene
from drivefuture_jax.metrics.pdm import route
from drivefuture_jax.metrics.pdm.cache_builder import AgentFrame, MapPolygon, SceneInputs
from drivefuture_jax.metrics.pdm.metric_cache import SCENE_ORIGINAL, SCENE_SYNTHETIC
from drivefuture_jax.metrics.pdm.simulation import PACIFICA

MAP_RADIUS = 100.0


def _agent_frame(frame) -> AgentFrame:
  """Boxes of one frame, ego frame -> global (x, y, heading, length, width)."""
  ann = frame.annotations
  if ann is None or len(ann) == 0:
    empty = np.zeros((0,), dtype=str)
    return AgentFrame(np.zeros((0, 5)), np.zeros((0, 2)), empty, empty)
  ego = np.asarray(frame.ego_pose, dtype=np.float64)
  b = np.asarray(ann.boxes, dtype=np.float64)
  pose = geometry.local_to_global(b[:, [0, 1, 6]], ego)
  gv = geometry.rotate(np.asarray(ann.velocities, dtype=np.float64)[:, :2], ego[2])
  boxes = np.concatenate([pose, b[:, 3:5]], -1)
  return AgentFrame(boxes, gv, np.asarray(ann.track_tokens, dtype=str), np.asarray(ann.names, str))


def drivable_polygons(graph: route.RoadGraph, center: np.ndarray, route_ids) -> list[MapPolygon]:
  """The PDM drivable map around a point (ego box centre), as builder polygons.

  Args:
    graph: the map's graph.
    center: (2,) query point.
    route_ids: corrected route roadblock ids (lanes of these are on route).
  """
  m = graph.map
  out = []
  for rb in m.ids_within("lane_groups_polygons", center, MAP_RADIUS).tolist():
    out.append(MapPolygon(rb, "roadblock", m.layer("lane_groups_polygons").geometry(rb)))
  for layer in ("lane_groups_polygons", "lane_group_connectors"):
    for rb in m.ids_within(layer, center, MAP_RADIUS).tolist():
      for lane in graph.roadblock_lanes.get(rb, []):
        kind = graph.lane_kind[lane]
        out.append(MapPolygon(lane, kind, graph.lane_polygon(lane), roadblock_id=rb))
  for layer, kind in (("intersections", "intersection"), ("carpark_areas", "carpark")):
    for i in m.ids_within(layer, center, MAP_RADIUS).tolist():
      out.append(MapPolygon(i, kind, m.layer(layer).geometry(i)))
  return out


def _lane_paths(graph: route.RoadGraph, lane_ids) -> dict:
  """Baseline paths of the lanes that have one (reactive traffic snaps vehicles to them)."""
  out = {}
  for i in lane_ids:
    try:
      out[i] = graph.lane_path(i)
    except route.RouteError:
      continue
  return out


def scene_inputs(scene: Scene, nuplan_map: NuplanMap) -> SceneInputs:
  """Builder inputs of one scene (stage 1 or stage 2).

  Args:
    scene: the scene, history and future frames in global coordinates.
    nuplan_map: the map of the scene's location.

  Returns:
    The inputs; the centerline is PDM-Closed's, from the corrected route.

  Raises:
    RouteError: the current frame has no route or the route does not fit the map.
  """
  h = scene.metadata.num_history_frames
  current = h - 1
  frames = scene.frames
  roadblocks = scene.require_route()
  poses = np.stack([np.asarray(f.ego_pose, dtype=np.float64) for f in frames])
  graph = route.road_graph(nuplan_map)
  pose = poses[current]
  center = geometry.along_heading(pose, PACIFICA.rear_axle_to_center)
  # The route correction needs the corrected ids before the on-route flags are known.
  nearby = drivable_polygons(graph, center, ())
  nearby_lanes = [p.id for p in nearby if p.kind in ("lane", "lane_connector")]
  info = route.route_info(graph, pose, roadblocks, nearby_lanes)
  lights = [
    [
      (str(i), bool(r))
      for i, r in zip(f.traffic_lights.lane_connector_ids, f.traffic_lights.is_red, strict=True)
    ]
    for f in frames[current:]
  ]
  for tl in scene.extended_traffic_lights or ():
    lights.append(
      [(str(i), bool(r)) for i, r in zip(tl.lane_connector_ids, tl.is_red, strict=True)]
    )
  return SceneInputs(
    token=scene.token,
    log_name=scene.metadata.log_name,
    timestamp_us=int(frames[current].timestamp),
    ego_poses=poses,
    ego_velocity=np.stack([np.asarray(f.ego_velocity, np.float64) for f in frames]),
    ego_acceleration=np.stack([np.asarray(f.ego_acceleration, np.float64) for f in frames]),
    current=current,
    agents=[_agent_frame(f) for f in frames],
    map_polygons=nearby,
    route_roadblock_ids=frozenset(info.roadblock_ids),
    traffic_lights=lights,
    centerline=info.centerline,
    speed_limit=info.speed_limit,
    lane_paths=_lane_paths(graph, nearby_lanes),
    lane_speed_limits={i: graph.speed_limit(i) for i in nearby_lanes},
    scene_type=SCENE_SYNTHETIC if scene.is_synthetic else SCENE_ORIGINAL,
  )
