"""Procedural road network of the synthetic world and its nuPlan map layers.

A world is a jittered 3x3 grid of nodes joined by two-way roads (one or two lanes per direction,
some of them bowed into curves). Degree-2 corner nodes are curves without traffic lights; the
other nodes are signalised intersections with lane connectors for straight, left and right
movements, stop polygons, crosswalks across every arm and one green phase per approach (so no
two conflicting movements ever have green together). Longer roads get a mid-block crosswalk,
every road walkways on both sides, and one straight outer road a carpark beside it.

All coordinates are in the location's projected metric CRS (UTM-like offsets as nuPlan's maps).
Every object id (GPKG fid) is unique across all layers, so roadblock ids never collide with
roadblock-connector ids. The traffic-light schedule lives here too, because both the traffic
simulation and the log writer read it.
"""

from __future__ import annotations

import dataclasses
import itertools
import zlib

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from drivefuture_jax.data.synthetic import geometry as geo
from drivefuture_jax.geometry import principal_value


@dataclasses.dataclass(frozen=True)
class LocationSpec:
  """A nuPlan map location: name, map version folder, projected CRS and a world origin.

  Attributes:
    name: nuPlan location name (a NAVSIM `map_location`).
    version: the version folder `<name>/<version>/map.gpkg`.
    crs: projected CRS written to the GPKG `meta` table and to every layer.
    origin: (x, y) of the synthetic world's south-west node, in that CRS.
  """

  name: str
  version: str
  crs: str
  origin: tuple[float, float]


LOCATIONS: tuple[LocationSpec, ...] = (
  LocationSpec("us-nv-las-vegas-strip", "9.15.1915", "EPSG:32611", (664_200.0, 3_997_400.0)),
  LocationSpec("us-ma-boston", "9.12.1817", "EPSG:32619", (331_400.0, 4_690_800.0)),
  LocationSpec("us-pa-pittsburgh-hazelwood", "9.17.1937", "EPSG:32617", (585_600.0, 4_477_100.0)),
  LocationSpec("sg-one-north", "9.17.1964", "EPSG:32648", (365_300.0, 143_200.0)),
)
LOCATION_BY_NAME = {loc.name: loc for loc in LOCATIONS}

GREEN, YELLOW, RED = 0, 1, 2
YELLOW_S, ALL_RED_S = 3.0, 2.0
STOP_LINE_TRAFFIC_LIGHT = 2  # nuPlan StopLineType.TRAFFIC_LIGHT


@dataclasses.dataclass(frozen=True)
class Element:
  """A lane or a lane connector: one edge of the lane graph.

  Attributes:
    fid: GPKG fid (lane_fid or lane connector fid).
    is_connector: False for a lane, True for a lane connector.
    group_fid: lane group (roadblock) or lane group connector (roadblock connector) fid.
    centerline: (M, 2) baseline path.
    cum: (M,) arc length of the baseline path.
    width: lane width in metres.
    speed_limit: m/s.
    node: intersection node a connector belongs to (-1 for lanes).
    approach: lane group a connector leaves (-1 for lanes); its traffic-light phase.
    has_light: whether a traffic light controls this connector.
    turn: "straight", "left" or "right" for connectors, "lane" for lanes.
  """

  fid: int
  is_connector: bool
  group_fid: int
  centerline: np.ndarray
  cum: np.ndarray
  width: float
  speed_limit: float
  node: int = -1
  approach: int = -1
  has_light: bool = False
  turn: str = "lane"

  @property
  def length(self) -> float:
    """Length of the baseline path in metres."""
    return float(self.cum[-1])


@dataclasses.dataclass(frozen=True)
class Crosswalk:
  """A crosswalk and where lanes cross it.

  Attributes:
    fid: GPKG fid.
    polygon: shapely polygon.
    center: (2,) centre point.
    axis: (2,) unit vector along which pedestrians walk.
    half_length: half of the walking length in metres (curb to curb plus margin).
    mid_block: True for the crosswalks in the middle of a road (pedestrians use these).
    lanes: lane fid -> (s_start, s_end, u) with the lane's arc-length interval inside the
      crosswalk and the lane centre's coordinate `u` along `axis`.
  """

  fid: int
  polygon: Polygon
  center: np.ndarray
  axis: np.ndarray
  half_length: float
  mid_block: bool
  lanes: dict


@dataclasses.dataclass(frozen=True)
class SignalPlan:
  """Per-approach signal plan of an intersection node.

  Attributes:
    node: node id.
    approaches: lane group fids in phase order.
    green: green time per approach in seconds.
    offset: cycle offset in seconds.
  """

  node: int
  approaches: tuple[int, ...]
  green: float
  offset: float

  @property
  def cycle(self) -> float:
    """Cycle length in seconds."""
    return len(self.approaches) * (self.green + YELLOW_S + ALL_RED_S)

  def state(self, approach: int, t: float) -> int:
    """Light state (GREEN, YELLOW or RED) for an approach at time `t` (seconds)."""
    slot = self.green + YELLOW_S + ALL_RED_S
    tau = (t + self.offset) % self.cycle
    k = int(tau // slot)
    if self.approaches[k] != approach:
      return RED
    r = tau - k * slot
    return GREEN if r < self.green else (YELLOW if r < self.green + YELLOW_S else RED)


@dataclasses.dataclass
class MapLayers:
  """Rows of every GPKG layer: name -> (geometries, {column: values}, geometry type)."""

  layers: dict = dataclasses.field(default_factory=dict)

  def add(self, layer: str, geom, geometry_type: str, **columns) -> None:
    """Appends one row to a layer (creating it with these columns on first use)."""
    if layer not in self.layers:
      self.layers[layer] = ([], {k: [] for k in columns}, geometry_type)
    geoms, cols, _ = self.layers[layer]
    geoms.append(geom)
    for k, v in columns.items():
      cols[k].append(v)


@dataclasses.dataclass
class World:
  """The road network of one map location, with its graph, signals and map layers.

  Attributes:
    location: the map location.
    elements: fid -> lane or lane connector.
    successors: fid -> fids of the elements that follow it.
    predecessors: fid -> fids of the elements that lead into it.
    group_lanes: lane group fid -> its lane fids (left to right).
    signals: node id -> signal plan (signalised nodes only).
    crosswalks: all crosswalks.
    walk_paths: (M, 2) polylines along walkways (where walking pedestrians go).
    parking_spots: (K, 3) x, y, yaw of carpark stalls.
    cone_spots: (C, 3) x, y, yaw of traffic cones on road shoulders.
    barrier_spots: (B, 3) x, y, yaw of barriers.
    light_heads: (connector fid, x, y) of the signal head that shows each connector's state.
    layers: the GPKG layer rows.
    bounds: (xmin, ymin, xmax, ymax) of the mapped area.
  """

  location: LocationSpec
  elements: dict
  successors: dict
  predecessors: dict
  group_lanes: dict
  signals: dict
  crosswalks: list
  walk_paths: list
  parking_spots: np.ndarray
  cone_spots: np.ndarray
  barrier_spots: np.ndarray
  light_heads: list
  layers: MapLayers
  bounds: tuple

  def light_state(self, fid: int, t: float) -> int:
    """State of the traffic light of a connector at time `t`; GREEN where there is none."""
    e = self.elements[fid]
    if not e.has_light:
      return GREEN
    return self.signals[e.node].state(e.approach, t)

  def light_connectors(self) -> list[int]:
    """Fids of all lane connectors with a traffic light, sorted."""
    return sorted(f for f, e in self.elements.items() if e.has_light)


def _poly(left: np.ndarray, right: np.ndarray) -> Polygon:
  """Polygon between a left and a right polyline running the same way."""
  p = Polygon(np.concatenate([left, right[::-1]], axis=0))
  return p if p.is_valid else p.buffer(0)


def _strip(line: np.ndarray, d_left: float, d_right: float) -> Polygon:
  """Polygon of the strip between two lateral offsets of a polyline."""
  return _poly(geo.offset(line, d_left), geo.offset(line, d_right))


def build_world(location: LocationSpec, seed: int) -> World:
  """Builds the road network of one location, deterministically for (location, seed).

  Args:
    location: the map location (gives the CRS origin).
    seed: world seed.

  Returns:
    The world with its lane graph, signal plans, pedestrian areas and GPKG layer rows.
  """
  rng = np.random.default_rng([seed, zlib.crc32(location.name.encode())])
  next_id = itertools.count(start=int(rng.integers(10_000, 20_000)) * 10)
  new_id = lambda: next(next_id)  # noqa: E731
  ox, oy = location.origin
  spacing = float(rng.uniform(115.0, 140.0))
  nodes = {}
  for i, j in itertools.product(range(3), range(3)):
    jitter = np.zeros(2) if (i, j) == (0, 0) else rng.uniform(-7.0, 7.0, 2)
    nodes[(i, j)] = np.array([ox + i * spacing, oy + j * spacing]) + jitter
  node_ids = {key: n for n, key in enumerate(sorted(nodes))}
  edges = [((i, j), (i + 1, j)) for i in range(2) for j in range(3)]
  edges += [((i, j), (i, j + 1)) for i in range(3) for j in range(2)]
  degree = {k: sum(k in e for e in edges) for k in nodes}
  carpark_edge = ((0, 0), (1, 0))
  layers = MapLayers()

  roads = []
  for a, b in edges:
    n_lanes = int(rng.choice([1, 2, 2]))
    width = float(rng.choice([3.3, 3.5, 3.7]))
    limit = float(rng.choice([11.18, 13.41, 13.41]))
    bow = 0.0 if (a, b) == carpark_edge else float(rng.choice([0.0, 0.0, -7.0, 7.0]))
    roads.append(dict(a=a, b=b, n=n_lanes, w=width, limit=limit, bow=bow))
  half = {k: 0.0 for k in nodes}
  for r in roads:
    for k in (r["a"], r["b"]):
      half[k] = max(half[k], r["n"] * r["w"])
  setback = {k: half[k] + (7.5 if degree[k] >= 3 else 3.0) for k in nodes}

  elements, successors, predecessors, group_lanes = {}, {}, {}, {}
  group_end_node, group_start_node, group_road = {}, {}, {}
  walk_paths, mid_crosswalks, road_polys = [], [], []

  def add_boundary(line: np.ndarray, kind: int) -> int:
    fid = new_id()
    layers.add("boundaries", LineString(line), "LineString", fid=fid, boundary_type_fid=kind)
    return fid

  for r_idx, r in enumerate(roads):
    pa, pb = nodes[r["a"]], nodes[r["b"]]
    u = (pb - pa) / np.linalg.norm(pb - pa)
    start = pa + setback[r["a"]] * u
    end = pb - setback[r["b"]] * u
    length = float(np.linalg.norm(end - start))
    s = np.linspace(0.0, length, max(2, int(length / 2.0)) + 1)
    normal = np.array([-u[1], u[0]])
    center = start + s[:, None] * u + (r["bow"] * np.sin(np.pi * s / length))[:, None] * normal
    r["center"], r["length"] = center, length
    total = r["n"] * r["w"]
    center_fid = add_boundary(center, 1)
    road_poly = _strip(center, total, -total)
    road_polys.append(road_poly)
    layers.add("road_segments", road_poly, "Polygon", fid=new_id())
    r["groups"] = {}
    for direction, line in (("ab", center), ("ba", center[::-1].copy())):
      g = new_id()
      r["groups"][direction] = g
      group_road[g] = r_idx
      group_start_node[g] = r["a"] if direction == "ab" else r["b"]
      group_end_node[g] = r["b"] if direction == "ab" else r["a"]
      layers.add(
        "lane_groups_polygons",
        _strip(line, 0.0, -total),
        "Polygon",
        fid=g,
        road_segment_fid=r_idx,
        from_node_fid=node_ids[group_start_node[g]],
        to_node_fid=node_ids[group_end_node[g]],
      )
      bounds_fids = [center_fid] + [
        add_boundary(geo.offset(line, -(k + 1) * r["w"]), 2 if k + 1 < r["n"] else 3)
        for k in range(r["n"])
      ]
      lanes = []
      for k in range(r["n"]):
        fid = new_id()
        cl = geo.offset(line, -(k + 0.5) * r["w"])
        elements[fid] = Element(fid, False, g, cl, geo.arc_length(cl), r["w"], r["limit"])
        layers.add(
          "lanes_polygons",
          _strip(line, -k * r["w"], -(k + 1) * r["w"]),
          "Polygon",
          fid=fid,
          lane_fid=fid,
          lane_group_fid=g,
          lane_index=k,
          left_boundary_fid=bounds_fids[k],
          right_boundary_fid=bounds_fids[k + 1],
          speed_limit_mps=r["limit"],
        )
        layers.add(
          "baseline_paths",
          LineString(cl),
          "LineString",
          fid=new_id(),
          lane_fid=fid,
          lane_connector_fid=-1,
        )
        lanes.append(fid)
      group_lanes[g] = lanes
      # Walkways on the right of each direction: together both sides of the road.
      walk = _strip(line, -total - 1.2, -total - 4.2)
      layers.add("walkways", walk, "Polygon", fid=new_id())
      walk_paths.append(geo.offset(line, -total - 2.7))
    if length > 70.0 and rng.uniform() < 0.7:
      mid_crosswalks.append((r_idx, float(rng.uniform(0.4, 0.6)) * length))

  # Lane connectors at every node.
  signals, light_heads = {}, []
  group_connectors = {}
  node_polys = {k: [] for k in nodes}
  stop_fid_of_lane = {}
  for key, pn in nodes.items():
    incoming = [g for g, n in group_end_node.items() if n == key]
    outgoing = [g for g, n in group_start_node.items() if n == key]
    signalised = degree[key] >= 3
    if signalised:
      ang = []
      for g in incoming:
        end_pt = elements[group_lanes[g][0]].centerline[-1]
        ang.append(np.arctan2(end_pt[1] - pn[1], end_pt[0] - pn[0]))
      order = tuple(g for _, g in sorted(zip(ang, incoming, strict=True)))
      plan = SignalPlan(node_ids[key], order, float(rng.uniform(6.0, 9.0)), 0.0)
      signals[node_ids[key]] = dataclasses.replace(plan, offset=float(rng.uniform(0.0, plan.cycle)))
      for g in incoming:
        for lf in group_lanes[g]:
          lane = elements[lf]
          p_end, h_end = lane.centerline[-1], geo.headings(lane.centerline)[-1]
          t = np.array([np.cos(h_end), np.sin(h_end)])
          nrm = np.array([-t[1], t[0]])
          hw = lane.width / 2.0
          corners = [
            p_end - 0.5 * t + hw * nrm,
            p_end + 1.0 * t + hw * nrm,
            p_end + 1.0 * t - hw * nrm,
            p_end - 0.5 * t - hw * nrm,
          ]
          sf = new_id()
          stop_fid_of_lane[lf] = sf
          layers.add(
            "stop_polygons",
            Polygon(corners),
            "Polygon",
            fid=sf,
            stop_polygon_type_fid=STOP_LINE_TRAFFIC_LIGHT,
          )
    for g_in in incoming:
      lanes_in = group_lanes[g_in]
      h_in = geo.headings(elements[lanes_in[0]].centerline)[-1]
      for g_out in outgoing:
        if group_road[g_out] == group_road[g_in]:
          continue
        lanes_out = group_lanes[g_out]
        h_out = geo.headings(elements[lanes_out[0]].centerline)[0]
        dh = float(principal_value(h_out - h_in))
        if abs(dh) > np.deg2rad(150):
          continue
        if not signalised or abs(dh) < np.deg2rad(35):
          # Every incoming lane goes on; where the road narrows, the outer lanes merge.
          turn = "straight"
          pairs = [(k, min(k, len(lanes_out) - 1)) for k in range(len(lanes_in))]
        elif dh > 0:
          turn, pairs = "left", [(0, 0)]
        else:
          turn, pairs = "right", [(len(lanes_in) - 1, len(lanes_out) - 1)]
        if not signalised:
          turn = "straight" if abs(dh) < np.deg2rad(35) else ("left" if dh > 0 else "right")
        gc = new_id()
        polys = []
        for ki, ko in pairs:
          li, lo = elements[lanes_in[ki]], elements[lanes_out[ko]]
          cl = geo.bezier(li.centerline[-1], h_in, lo.centerline[0], h_out, step=1.0)
          fid = new_id()
          elements[fid] = Element(
            fid,
            True,
            gc,
            cl,
            geo.arc_length(cl),
            li.width,
            min(li.speed_limit, lo.speed_limit),
            node=node_ids[key],
            approach=g_in if signalised else -1,
            has_light=signalised,
            turn=turn,
          )
          successors.setdefault(li.fid, []).append(fid)
          successors[fid] = [lo.fid]
          predecessors.setdefault(lo.fid, []).append(fid)
          predecessors[fid] = [li.fid]
          poly = LineString(cl).buffer(li.width / 2.0, cap_style="flat")
          polys.append(poly)
          lb = add_boundary(geo.offset(cl, li.width / 2.0), 4)
          rb = add_boundary(geo.offset(cl, -li.width / 2.0), 4)
          stops = str(stop_fid_of_lane[li.fid]) if signalised else ""
          layers.add(
            "lane_connectors",
            LineString(cl),
            "LineString",
            fid=fid,
            exit_lane_fid=li.fid,
            entry_lane_fid=lo.fid,
            lane_group_connector_fid=gc,
            speed_limit_mps=elements[fid].speed_limit,
            traffic_light_stop_line_fids=stops,
          )
          layers.add(
            "gen_lane_connectors_scaled_width_polygons",
            poly,
            "Polygon",
            fid=new_id(),
            lane_connector_fid=fid,
            left_boundary_fid=lb,
            right_boundary_fid=rb,
          )
          layers.add(
            "baseline_paths",
            LineString(cl),
            "LineString",
            fid=new_id(),
            lane_fid=-1,
            lane_connector_fid=fid,
          )
          if signalised:
            p0 = li.centerline[-1]
            t = np.array([np.cos(h_in), np.sin(h_in)])
            head = p0 + 1.0 * t - (li.width / 2.0 + 0.3) * np.array([-t[1], t[0]])
            light_heads.append((fid, float(head[0]), float(head[1])))
        union = shapely.union_all(polys)
        group_connectors[gc] = (g_in, g_out, union)
        node_polys[key].append(union)

  # Intersections (every node: signalised ones and curves), then their connector groups.
  intersection_fid = {}
  for key in nodes:
    fid = new_id()
    intersection_fid[key] = fid
    hull = shapely.union_all(node_polys[key]).convex_hull
    layers.add(
      "intersections",
      hull,
      "Polygon",
      fid=fid,
      intersection_type_fid=1 if degree[key] >= 3 else 0,
    )
  for gc, (g_in, g_out, union) in group_connectors.items():
    layers.add(
      "lane_group_connectors",
      union if union.geom_type == "Polygon" else union.convex_hull,
      "Polygon",
      fid=gc,
      from_lane_group_fid=g_in,
      to_lane_group_fid=g_out,
      intersection_fid=intersection_fid[group_end_node[g_in]],
    )

  # Crosswalks: across every arm of signalised nodes, and mid-block on some roads.
  crosswalks = []

  def add_crosswalk(center, along, total, mid_block, lanes_to_check):
    along = along / np.linalg.norm(along)
    axis = np.array([-along[1], along[0]])
    hl = total + 0.5
    corners = [
      center + 1.75 * along + hl * axis,
      center - 1.75 * along + hl * axis,
      center - 1.75 * along - hl * axis,
      center + 1.75 * along - hl * axis,
    ]
    poly = Polygon(corners)
    fid = new_id()
    layers.add("crosswalks", poly, "Polygon", fid=fid)
    lanes = {}
    for lf in lanes_to_check:
      e = elements[lf]
      inter = LineString(e.centerline).intersection(poly)
      if inter.is_empty:
        continue
      line = LineString(e.centerline)
      pts = np.asarray(inter.coords) if inter.geom_type == "LineString" else None
      if pts is None or len(pts) < 2:
        continue
      s0, s1 = sorted(line.project(shapely.Point(p)) for p in (pts[0], pts[-1]))
      mid = np.array(geo.pose_at(e.centerline, e.cum, 0.5 * (s0 + s1))[:2])
      lanes[lf] = (s0, s1, float(np.dot(mid - center, axis)))
    crosswalks.append(Crosswalk(fid, poly, center, axis, hl + 1.5, mid_block, lanes))

  for r_idx, s_mid in mid_crosswalks:
    r = roads[r_idx]
    x, y, yaw = geo.pose_at(r["center"], geo.arc_length(r["center"]), s_mid)
    lanes = group_lanes[r["groups"]["ab"]] + group_lanes[r["groups"]["ba"]]
    add_crosswalk(
      np.array([x, y]), np.array([np.cos(yaw), np.sin(yaw)]), r["n"] * r["w"], True, lanes
    )
  for r in roads:
    for end_key, idx, sign in ((r["a"], 0, -1.0), (r["b"], -1, 1.0)):
      if degree[end_key] < 3:
        continue
      hs = geo.headings(r["center"])
      h = hs[idx]
      t = sign * np.array([np.cos(h), np.sin(h)])
      add_crosswalk(r["center"][idx] + 3.0 * t, t, r["n"] * r["w"], False, [])

  # Carpark beside the straight outer road, away from the grid centre.
  r = next(rr for rr in roads if (rr["a"], rr["b"]) == carpark_edge)
  cl = r["center"]
  mid = cl[len(cl) // 2]
  u = (cl[-1] - cl[0]) / np.linalg.norm(cl[-1] - cl[0])
  out = np.array([u[1], -u[0]])  # right of a->b on the south edge points away from the grid
  total = r["n"] * r["w"]
  near, depth, half_len = total + 5.5, 19.0, 20.0
  carpark = Polygon(
    [
      mid - half_len * u + near * out,
      mid + half_len * u + near * out,
      mid + half_len * u + (near + depth) * out,
      mid - half_len * u + (near + depth) * out,
    ]
  )
  layers.add("carpark_areas", carpark, "Polygon", fid=new_id())
  yaw_in = float(np.arctan2(out[1], out[0]))
  spots = []
  for k in range(13):
    along = -half_len + 2.0 + k * 2.8
    for row, dist in ((0, near + 3.2), (1, near + depth - 3.2)):
      p = mid + along * u + dist * out
      spots.append((p[0], p[1], yaw_in if row == 0 else yaw_in + np.pi))
  parking_spots = np.array(spots)
  u_yaw = float(np.arctan2(u[1], u[0]))
  barrier_spots = np.array(
    [(*(mid + a * u + (near + 0.6) * out), u_yaw) for a in (-half_len + 1.0, half_len - 1.0)]
  )

  # Traffic cones on road shoulders.
  cones = []
  for r in rng.choice(len(roads), size=3, replace=False):
    rr = roads[int(r)]
    line = rr["center"] if rng.uniform() < 0.5 else rr["center"][::-1].copy()
    edge = geo.offset(line, -(rr["n"] * rr["w"] + 0.5))
    cum = geo.arc_length(edge)
    s0 = float(rng.uniform(0.25, 0.6)) * cum[-1]
    for k in range(4):
      cones.append(geo.pose_at(edge, cum, s0 + 2.5 * k))
  cone_spots = np.array(cones)

  # Drivable area (road segments, intersections and the carpark) and a far-away placeholder
  # for generic drivable areas, which this world does not have.
  drivable = shapely.union_all(road_polys + [g for v in node_polys.values() for g in v] + [carpark])
  layers.add("drivable_area", drivable, "Unknown", fid=new_id())
  far = shapely.box(ox - 5000.0, oy - 5000.0, ox - 4990.0, oy - 4990.0)
  layers.add("generic_drivable_areas", far, "Polygon", fid=new_id())

  xs = np.concatenate([e.centerline[:, 0] for e in elements.values()])
  ys = np.concatenate([e.centerline[:, 1] for e in elements.values()])
  margin = 45.0
  bounds = (xs.min() - margin, ys.min() - margin, xs.max() + margin, ys.max() + margin)
  for fid in elements:
    successors.setdefault(fid, [])
    predecessors.setdefault(fid, [])
  return World(
    location=location,
    elements=elements,
    successors=successors,
    predecessors=predecessors,
    group_lanes=group_lanes,
    signals=signals,
    crosswalks=crosswalks,
    walk_paths=walk_paths,
    parking_spots=parking_spots,
    cone_spots=cone_spots,
    barrier_spots=barrier_spots,
    light_heads=light_heads,
    layers=layers,
    bounds=bounds,
  )
