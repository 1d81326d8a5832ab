"""Route handling of NAVSIM's PDM-Closed: roadblock correction, starting lane, centerline.

Follows `route_utils.route_roadblock_correction` (backward/forward breadth-first search over
roadblocks, linking gaps, cutting loops), `AbstractPDMPlanner._get_starting_lane` and
`_get_discrete_centerline` (Dijkstra over the route's lanes, cost = baseline length, up to 30
roadblocks ahead). The lane graph is read once per map from the nuPlan GPKG layers.

Roadblocks are lane groups and lane-group connectors; lanes are lanes and lane connectors.
Shapes: M baseline vertices, C centerline vertices.
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np
import shapely

from drivefuture_jax.data.errors import RouteError
from drivefuture_jax.data.maps import NuplanMap
from drivefuture_jax.geometry import (
  along_heading,
  box_corners,
  normalize_angle,
  with_vertex_headings,
)
from drivefuture_jax.metrics.pdm.simulation import PACIFICA

HEADING_ERROR_THRESHOLD = np.pi / 4
DISPLACEMENT_ERROR_THRESHOLD = 3.0
SEARCH_DEPTH_BACKWARD = 15
SEARCH_DEPTH_FORWARD = 30
CENTERLINE_SEARCH_DEPTH = 30


class RoadGraph:
  """Roadblock and lane graphs of one map.

  Attributes:
    roadblock_kind: roadblock id -> "lane_group" or "lane_group_connector".
    roadblock_out, roadblock_in: roadblock id -> successor / predecessor roadblock ids.
    roadblock_lanes: roadblock id -> its lane (or lane connector) ids, in layer order.
    lane_roadblock: lane id -> roadblock id.
    lane_out: lane id -> successor lane ids (lane -> connectors -> lane).
  """

  def __init__(self, nuplan_map: NuplanMap):
    self.map = nuplan_map
    self._paths: dict[str, np.ndarray] = {}
    groups = nuplan_map.layer("lane_groups_polygons")
    connectors = nuplan_map.layer("lane_group_connectors")
    lanes = nuplan_map.layer("lanes_polygons")
    lane_connectors = nuplan_map.layer("lane_connectors")
    self.roadblock_kind = {str(i): "lane_group" for i in groups.ids.tolist()}
    self.roadblock_kind.update({str(i): "lane_group_connector" for i in connectors.ids.tolist()})
    self.roadblock_out = collections.defaultdict(list)
    self.roadblock_in = collections.defaultdict(list)
    frm = connectors.column("from_lane_group_fid").tolist()
    to = connectors.column("to_lane_group_fid").tolist()
    for cid, a, b in zip(connectors.ids.tolist(), frm, to, strict=True):
      self.roadblock_out[a].append(cid)
      self.roadblock_in[cid].append(a)
      self.roadblock_out[cid].append(b)
      self.roadblock_in[b].append(cid)
    self.roadblock_lanes = collections.defaultdict(list)
    self.lane_roadblock = {}
    self.lane_kind = {}
    for lid, g in zip(lanes.ids.tolist(), lanes.column("lane_group_fid").tolist(), strict=True):
      self.roadblock_lanes[g].append(lid)
      self.lane_roadblock[lid] = g
      self.lane_kind[lid] = "lane"
    lc_ids = lane_connectors.ids.tolist()
    lc_group = lane_connectors.column("lane_group_connector_fid").tolist()
    for lid, g in zip(lc_ids, lc_group, strict=True):
      self.roadblock_lanes[g].append(lid)
      self.lane_roadblock[lid] = g
      self.lane_kind[lid] = "lane_connector"
    self.lane_out = collections.defaultdict(list)
    exit_lane = lane_connectors.column("exit_lane_fid").tolist()
    entry_lane = lane_connectors.column("entry_lane_fid").tolist()
    for lid, a, b in zip(lc_ids, exit_lane, entry_lane, strict=True):
      self.lane_out[a].append(lid)
      self.lane_out[lid].append(b)
    base = nuplan_map.layer("baseline_paths")
    self._baseline_row = {}
    for column in ("lane_connector_fid", "lane_fid"):
      for k, v in enumerate(base.column(column).tolist()):
        if v not in ("", "-1"):
          self._baseline_row[v] = k
    self._speed = {}
    for layer in (lanes, lane_connectors):
      if "speed_limit_mps" in layer.attributes:
        for lid, v in zip(layer.ids.tolist(), layer.attributes["speed_limit_mps"], strict=True):
          v = float(v) if v is not None and v == v else None
          self._speed[lid] = v if v is not None and v > 0 else None
    lc_poly = nuplan_map.layer("gen_lane_connectors_scaled_width_polygons")
    self._lc_polygon_row = {
      str(c): k for k, c in enumerate(lc_poly.column("lane_connector_fid").tolist())
    }

  def has_roadblock(self, roadblock_id: str) -> bool:
    return roadblock_id in self.roadblock_kind

  def roadblock_polygon(self, roadblock_id: str):
    kind = self.roadblock_kind[roadblock_id]
    layer = "lane_groups_polygons" if kind == "lane_group" else "lane_group_connectors"
    return self.map.layer(layer).geometry(roadblock_id)

  def lane_polygon(self, lane_id: str):
    """Lane polygon (`lanes_polygons`) or lane-connector polygon (scaled-width layer)."""
    if self.lane_kind[lane_id] == "lane":
      return self.map.layer("lanes_polygons").geometry(lane_id)
    layer = self.map.layer("gen_lane_connectors_scaled_width_polygons")
    return layer.geometries[self._lc_polygon_row[lane_id]]

  def lane_path(self, lane_id: str) -> np.ndarray:
    """(M, 3) baseline discrete path (x, y, heading) of a lane or lane connector."""
    if lane_id in self._paths:
      return self._paths[lane_id]
    if lane_id not in self._baseline_row:
      raise RouteError(
        f"lane {lane_id!r} of map {self.map.location} ({self.map.path}) has no baseline path: "
        "the map is incomplete; regenerate or download it again"
      )
    geom = self.map.layer("baseline_paths").geometries[self._baseline_row[lane_id]]
    path = with_vertex_headings(shapely.get_coordinates(geom)[:, :2])
    self._paths[lane_id] = path
    return path

  def lane_length(self, lane_id: str) -> float:
    """Baseline length (m), the Dijkstra edge cost."""
    p = self.lane_path(lane_id)[:, :2]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=-1).sum())

  def speed_limit(self, lane_id: str) -> float | None:
    return self._speed.get(lane_id)


_GRAPHS: dict[int, tuple[NuplanMap, RoadGraph]] = {}


def road_graph(nuplan_map: NuplanMap) -> RoadGraph:
  """The map's graph, built on first use and kept for the process."""
  key = id(nuplan_map)
  if key not in _GRAPHS or _GRAPHS[key][0] is not nuplan_map:
    _GRAPHS[key] = (nuplan_map, RoadGraph(nuplan_map))
  return _GRAPHS[key][1]


# ---------------------------------------------------------------------------------------------
# Roadblock correction


def _nearest_vertex(path: np.ndarray, xy: np.ndarray) -> tuple[float, float]:
  """(displacement, heading at the nearest vertex) of a (M, 3) path to a point."""
  d = np.sqrt(((path[:, :2] - xy[None]) ** 2).sum(-1))
  i = int(np.argmin(d))
  return float(d[i]), float(path[i, 2])


def current_roadblock_candidates(graph: RoadGraph, pose: np.ndarray, route: list[str]):
  """`get_current_roadblock_candidates`: (best roadblock id, candidate ids) at a rear-axle pose."""
  m = graph.map
  xy = np.asarray(pose[:2], dtype=np.float64)
  layers = ("lane_groups_polygons", "lane_group_connectors")
  cands = [str(i) for name in layers for i in m.ids_within(name, xy, 1.0).tolist()]
  if not cands:
    point = shapely.Point(*xy)
    for name in layers:
      layer = m.layer(name)
      if len(layer):
        row = int(np.argmin(shapely.distance(layer.geometries, point)))
        cands.append(str(layer.ids[row]))
  route_set = set(route)
  on_route, on_route_err, other, other_err = [], [], [], []
  rb_disp = []
  for rb in cands:
    best_disp = np.inf
    for lane in graph.roadblock_lanes.get(rb, []):
      disp, heading = _nearest_vertex(graph.lane_path(lane), xy)
      herr = abs(float(normalize_angle(heading - pose[2])))
      best_disp = min(best_disp, disp)
      if herr < HEADING_ERROR_THRESHOLD and disp < DISPLACEMENT_ERROR_THRESHOLD:
        if rb in route_set:
          on_route.append(rb)
          on_route_err.append(disp)
        else:
          other.append(rb)
          other_err.append(disp)
    rb_disp.append(best_disp)
  if on_route:
    return on_route[int(np.argmin(on_route_err))], on_route
  if other:
    return other[int(np.argmin(other_err))], other
  if not cands:
    raise RouteError(f"map {m.location} has no roadblocks: it is not a usable nuPlan map")
  return cands[int(np.argmin(rb_disp))], cands


def _bfs(graph: RoadGraph, start: str, targets, max_depth: int, forward: bool):
  """`BreadthFirstSearchRoadBlock.search`: (path ids, found); backward paths start at the goal."""
  targets = [targets] if isinstance(targets, str) else list(targets)
  queue = collections.deque([start, None])
  parent = {f"{start}_1": None}
  end, end_depth, depth, found = start, 1, 1, False
  while queue:
    cur = queue.popleft()
    if depth > max_depth:
      break
    if cur is None:
      depth += 1
      queue.append(None)
      if queue[0] is None:
        break
      continue
    if cur in targets and depth <= max_depth:
      end, end_depth, found = cur, depth, True
      break
    nxt = graph.roadblock_out.get(cur, []) if forward else graph.roadblock_in.get(cur, [])
    for e in nxt:
      queue.append(e)
      parent[f"{e}_{depth + 1}"] = cur
      end, end_depth = e, depth + 1
  path = [end]
  d = end_depth
  while parent.get(f"{end}_{d}") is not None:
    end = parent[f"{end}_{d}"]
    path.append(end)
    d -= 1
  if forward:
    path.reverse()
  return path, found


def _remove_route_loops(graph: RoadGraph, route: list[str]) -> list[str]:
  """Cuts the route at the first roadblock connector overlapping an earlier one by > 1 m^2."""
  seen = []
  for idx, rb in enumerate(route):
    if graph.roadblock_kind.get(rb) != "lane_group_connector":
      continue
    poly = graph.roadblock_polygon(rb)
    if not seen:
      seen.append(poly)
      continue
    if any(g.intersects(poly) and g.intersection(poly).area > 1.0 for g in seen):
      return route[:idx] if idx else route
    seen.append(poly)
  return route


def correct_route(graph: RoadGraph, pose: np.ndarray, route_roadblock_ids) -> list[str]:
  """`route_roadblock_correction`: the corrected roadblock ids of a route at a rear-axle pose.

  Args:
    graph: the map's graph.
    pose: (3,) global rear-axle pose.
    route_roadblock_ids: the frame's `roadblock_ids`.

  Returns:
    Roadblock ids, duplicates removed, in route order.

  Raises:
    RouteError: the route is empty or names roadblocks the map lacks.
  """
  route = list(dict.fromkeys(str(i) for i in route_roadblock_ids))
  if not route:
    raise RouteError("empty route: the scene has no roadblock_ids; filter with has_route=True")
  missing = [r for r in route if not graph.has_roadblock(r)]
  if missing:
    raise RouteError(
      f"route roadblocks {missing[:3]} are not in map {graph.map.location} ({graph.map.path}): "
      "the log and the map do not match; check NUPLAN_MAPS_ROOT and the log's map_location"
    )
  start, start_cands = current_roadblock_candidates(graph, pose, route)
  if start not in route:
    path, found = _bfs(graph, route[0], start_cands, SEARCH_DEPTH_BACKWARD, forward=False)
    if found:
      # The backward path runs [ego's roadblock, ..., route[0]] in driving order.
      route = path[:-1] + route
    else:
      path, found = _bfs(graph, start, route[:3], SEARCH_DEPTH_FORWARD, forward=True)
      if found:
        end_idx = route.index(path[-1])
        route = path + route[end_idx + 1 :]
  # Link consecutive roadblocks that are not adjacent.
  inserts = {}
  for i in range(len(route) - 1):
    if route[i] in graph.roadblock_in.get(route[i + 1], []):
      continue
    path, found = _bfs(graph, route[i], route[i + 1], SEARCH_DEPTH_FORWARD, forward=True)
    if found and len(path) >= 3:
      inserts[i] = path[1:-1]
  offset = 1
  for i, path in inserts.items():
    route[i + offset : i + offset] = path
    offset += len(path)
  return _remove_route_loops(graph, route)


# ---------------------------------------------------------------------------------------------
# Starting lane and centerline


def _ego_footprint(pose: np.ndarray):
  """Shapely polygon of the ego box at a rear-axle pose."""
  centre = along_heading(pose, PACIFICA.rear_axle_to_center)
  corners = box_corners(centre[0], centre[1], pose[2], PACIFICA.length, PACIFICA.width)
  return shapely.Polygon(corners)


def starting_lane(graph: RoadGraph, pose: np.ndarray, route_lanes: list[str], nearby_lanes):
  """`_get_starting_lane`: the on-route lane under the rear axle with the smallest heading error,
  else the first route lane holding the box centre, else the route lane nearest the footprint.

  Args:
    graph: the map's graph.
    pose: (3,) global rear-axle pose.
    route_lanes: lane ids of the corrected route.
    nearby_lanes: lane and lane-connector ids of the drivable map around the ego.
  """
  xy = np.asarray(pose[:2], dtype=np.float64)
  point = shapely.Point(*xy)
  route_set = set(route_lanes)
  best, best_err = None, np.inf
  for lane in nearby_lanes:
    if lane not in route_set or not graph.lane_polygon(lane).intersects(point):
      continue
    _, heading = _nearest_vertex(graph.lane_path(lane), xy)
    err = abs(float(normalize_angle(heading - pose[2])))
    if err < best_err:
      best, best_err = lane, err
  if best is not None:
    return best
  c, s = np.cos(pose[2]), np.sin(pose[2])
  off = PACIFICA.rear_axle_to_center
  center = shapely.Point(xy[0] + off * c, xy[1] + off * s)
  footprint = _ego_footprint(pose)
  closest = np.inf
  for lane in route_lanes:
    poly = graph.lane_polygon(lane)
    if poly.contains(center):
      return lane
    d = poly.distance(footprint)
    if d < closest:
      best, closest = lane, d
  if best is None:
    raise RouteError(f"route has no lanes in map {graph.map.location}: check the route ids")
  return best


def dijkstra_lanes(graph: RoadGraph, start: str, candidates: set, target_roadblock: str):
  """NAVSIM's lane-level `Dijkstra.search`: lane ids from `start` to a lane of the target
  roadblock (or to the cheapest deepest lane reached), cost = baseline length."""
  queue, frontier, dist, depth = [start], [start], [1.0], [1]
  parent = {start: None}
  expanded, expanded_dist, expanded_depth = [], [], []
  expanded_set = set()
  end, found = start, False
  while queue:
    d, idx = min((v, i) for i, v in enumerate(dist))
    cur, cur_depth = queue[idx], depth[idx]
    del dist[idx], queue[idx], frontier[idx], depth[idx]
    if graph.lane_roadblock.get(cur) == target_roadblock:
      end, found = cur, True
      break
    expanded.append(cur)
    expanded_set.add(cur)
    expanded_dist.append(d)
    expanded_depth.append(cur_depth)
    for nxt in graph.lane_out.get(cur, []):
      if nxt not in candidates:
        continue
      alt = d + graph.lane_length(nxt)
      if nxt not in expanded_set and nxt not in frontier:
        parent[nxt] = cur
        queue.append(nxt)
        frontier.append(nxt)
        dist.append(alt)
        depth.append(cur_depth + 1)
      elif nxt in frontier:
        j = frontier.index(nxt)
        if alt < dist[j]:
          parent[nxt] = cur
          dist[j] = alt
          depth[j] = cur_depth + 1
  if not found:
    deepest = max(expanded_depth)
    at = [i for i, v in enumerate(expanded_depth) if v == deepest]
    _, k = min((expanded_dist[i], i) for i in at)
    end = expanded[k]
  path = [end]
  while parent[path[-1]] is not None:
    path.append(parent[path[-1]])
  return path[::-1], found


@dataclasses.dataclass(frozen=True)
class RouteInfo:
  """What PDM-Closed derives from the route at the current frame.

  Attributes:
    roadblock_ids: corrected route roadblock ids.
    lane_ids: lanes and lane connectors of those roadblocks (`route_lane_ids`).
    starting_lane: the lane PDM-Closed starts from.
    centerline: (C, 3) concatenated baseline discrete paths (x, y, heading) of the Dijkstra lane
      sequence, joint vertices repeated as NAVSIM concatenates them.
    speed_limit: speed limit of the starting lane in m/s, or None.
  """

  roadblock_ids: tuple[str, ...]
  lane_ids: tuple[str, ...]
  starting_lane: str
  centerline: np.ndarray
  speed_limit: float | None


def route_info(graph: RoadGraph, pose: np.ndarray, route_roadblock_ids, nearby_lanes) -> RouteInfo:
  """Corrects the route and extracts PDM-Closed's centerline.

  Args:
    graph: the map's graph.
    pose: (3,) global rear-axle pose of the current frame.
    route_roadblock_ids: the current frame's `roadblock_ids`.
    nearby_lanes: lane and lane-connector ids of the drivable map around the ego.

  Returns:
    The route information.
  """
  route = correct_route(graph, pose, route_roadblock_ids)
  lanes = [lane for rb in route for lane in graph.roadblock_lanes.get(rb, [])]
  if not lanes:
    raise RouteError(
      f"route {route[:3]}... of map {graph.map.location} has no lanes: the map is incomplete"
    )
  start = starting_lane(graph, pose, lanes, nearby_lanes)
  rb = graph.lane_roadblock[start]
  start_idx = route.index(rb) if rb in route else 0
  window = route[start_idx : start_idx + CENTERLINE_SEARCH_DEPTH]
  plan, _ = dijkstra_lanes(graph, start, set(lanes), window[-1])
  centerline = np.concatenate([graph.lane_path(lane) for lane in plan], axis=0)
  if len(centerline) < 2:
    raise RouteError(
      f"lane {start} of map {graph.map.location} has a baseline path of one vertex: the map is "
      "broken (a baseline path needs two vertices)"
    )
  return RouteInfo(tuple(route), tuple(lanes), start, centerline, graph.speed_limit(start))
