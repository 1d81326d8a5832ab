"""nuPlan GPKG maps read with pyogrio and shapely (no nuplan-devkit).

`$NUPLAN_MAPS_ROOT/nuplan-maps-v1.0.json` names a version per location; the map of a location
is `<root>/<location>/<version>/map.gpkg`. Each vector layer becomes a frozen `MapLayer`: string
ids (the GPKG fids, as nuPlan casts them), a shapely geometry array, attribute columns as numpy
arrays (id columns as strings, "" where unset) and an STRtree for spatial queries. Geometry is in
the CRS named by the `meta` table's `projectedCoordSystem`, as nuPlan reprojects it.

Roadblocks are lane groups (`lane_groups_polygons`) and lane-group connectors
(`lane_group_connectors`); the lanes of a roadblock are `lanes_polygons` rows with that
`lane_group_fid`, its lane connectors `lane_connectors` rows with that `lane_group_connector_fid`.
Shapes by name: N points, M vertices.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from drivefuture_jax.data.errors import MapError, RouteError
from drivefuture_jax.data.paths import ENV_NUPLAN_MAPS_ROOT, NavsimPaths

NUPLAN_MAP_VERSION = "nuplan-maps-v1.0"
"""Map version folder and json name; hard-coded in NAVSIM (NUPLAN_MAP_VERSION is not read)."""

MAP_LOCATIONS = (
  "sg-one-north",
  "us-ma-boston",
  "us-nv-las-vegas-strip",
  "us-pa-pittsburgh-hazelwood",
)
LOCATION_ALIASES = {"las_vegas": "us-nv-las-vegas-strip"}
"""Location names in logs that NAVSIM maps onto a map location."""

REQUIRED_LAYERS = (
  "lanes_polygons",
  "lane_connectors",
  "lane_groups_polygons",
  "lane_group_connectors",
  "baseline_paths",
  "boundaries",
  "intersections",
  "stop_polygons",
  "crosswalks",
  "walkways",
  "carpark_areas",
  "gen_lane_connectors_scaled_width_polygons",
)
"""Layers the PDM metric and the BEV labels read; a map lacking one is an error."""

OPTIONAL_LAYERS = ("road_segments", "generic_drivable_areas")
"""Loaded when present (nuPlan's DRIVABLE_AREA is made of them)."""

DRIVABLE_LAYERS = (
  "lanes_polygons",
  "gen_lane_connectors_scaled_width_polygons",
  "lane_groups_polygons",
  "lane_group_connectors",
  "intersections",
  "carpark_areas",
  "road_segments",
  "generic_drivable_areas",
)
"""Layers whose union is the drivable area."""

PDM_DRIVABLE_LAYERS = (
  "lane_groups_polygons",
  "lane_group_connectors",
  "intersections",
  "carpark_areas",
)
"""Layers of the PDM scorer's drivable-area map (ROADBLOCK, ROADBLOCK_CONNECTOR, INTERSECTION,
CARPARK_AREA)."""

_EPSG = re.compile(r"^\s*epsg\s*:\s*(\d+)\s*$", re.IGNORECASE)


def canonical_location(location: str) -> str:
  """Map location of a log's `map_location` (aliases resolved)."""
  return LOCATION_ALIASES.get(location, location)


@dataclasses.dataclass(frozen=True, eq=False)
class MapLayer:
  """One vector layer of a map.

  Attributes:
    name: GPKG layer name.
    ids: (K,) str object ids (the GPKG fids as strings).
    geometries: (K,) shapely geometries.
    attributes: column name -> (K,) array; id columns (`*_fid`, `*_fids`) as str.
  """

  name: str
  ids: np.ndarray
  geometries: np.ndarray
  attributes: Mapping[str, np.ndarray]

  def __len__(self) -> int:
    return int(self.ids.shape[0])

  @functools.cached_property
  def tree(self) -> shapely.STRtree:
    """STRtree over the geometries (built on first use)."""
    return shapely.STRtree(self.geometries)

  @functools.cached_property
  def _row_of(self) -> dict[str, int]:
    return {str(i): k for k, i in enumerate(self.ids.tolist())}

  @functools.cached_property
  def union(self) -> Any:
    """Union of all geometries, prepared for fast point tests."""
    geometry = shapely.union_all(self.geometries) if len(self) else shapely.Polygon()
    shapely.prepare(geometry)
    return geometry

  def has(self, object_id: str) -> bool:
    return str(object_id) in self._row_of

  def row(self, object_id: str) -> int:
    """Row index of an id.

    Raises:
      MapError: the id is not in the layer.
    """
    try:
      return self._row_of[str(object_id)]
    except KeyError:
      raise MapError(f"id {object_id!r} is not in map layer {self.name!r}") from None

  def geometry(self, object_id: str) -> Any:
    """The geometry of one object."""
    return self.geometries[self.row(object_id)]

  def column(self, name: str) -> np.ndarray:
    """(K,) attribute column.

    Raises:
      MapError: the layer has no such column.
    """
    if name not in self.attributes:
      raise MapError(
        f"map layer {self.name!r} has no column {name!r} (columns: {sorted(self.attributes)}): "
        "the map is not in nuPlan's format"
      )
    return self.attributes[name]

  def value(self, object_id: str, name: str) -> Any:
    """One attribute of one object."""
    return self.column(name)[self.row(object_id)]

  def rows_where(self, name: str, value: str) -> np.ndarray:
    """(R,) int row indices whose column `name` equals `value` (string comparison)."""
    return np.flatnonzero(self.column(name) == str(value))

  def ids_within(self, point: Sequence[float], radius: float) -> np.ndarray:
    """(R,) str ids of the objects within `radius` metres of `point` (x, y), sorted by row.

    Same selection as nuPlan's `get_proximal_map_objects` (geometry intersects the disc), with an
    exact disc instead of a buffered polygon.
    """
    if len(self) == 0:
      return self.ids[:0]
    rows = self.tree.query(shapely.Point(point[0], point[1]), predicate="dwithin", distance=radius)
    return self.ids[np.sort(rows)]

  def contains_xy(self, xy: np.ndarray) -> np.ndarray:
    """(N,) bool: which of the (N, 2) points lie inside some geometry of the layer."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(self) == 0:
      return np.zeros(xy.shape[0], dtype=bool)
    return shapely.contains_xy(self.union, xy[:, 0], xy[:, 1])

  def ids_at(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (point, object) pairs where an object's geometry covers a point.

    Args:
      xy: (N, 2) points.

    Returns:
      (point_index (R,) int, ids (R,) str), sorted by point then row.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(self) == 0 or xy.shape[0] == 0:
      return np.zeros((0,), dtype=np.int64), self.ids[:0]
    points = shapely.points(xy)
    point_index, rows = self.tree.query(points, predicate="intersects")
    order = np.lexsort((rows, point_index))
    return point_index[order].astype(np.int64), self.ids[rows[order]]


@dataclasses.dataclass(frozen=True)
class RouteLanes:
  """Lanes and lane connectors of a route, roadblock by roadblock.

  Attributes:
    roadblock_ids: the route's roadblock ids, in route order.
    lane_ids: per roadblock, its lane ids (lane group) sorted by lane_index, or () for a
      connector.
    lane_connector_ids: per roadblock, its lane connector ids (lane-group connector), or ().
  """

  roadblock_ids: tuple[str, ...]
  lane_ids: tuple[tuple[str, ...], ...]
  lane_connector_ids: tuple[tuple[str, ...], ...]

  def all_lane_ids(self) -> tuple[str, ...]:
    """Every lane id of the route, in route order."""
    return tuple(i for ids in self.lane_ids for i in ids)

  def all_lane_connector_ids(self) -> tuple[str, ...]:
    """Every lane connector id of the route, in route order."""
    return tuple(i for ids in self.lane_connector_ids for i in ids)


def _string_ids(values: np.ndarray) -> np.ndarray:
  """Id column -> str, with "" for unset ids (None, NaN, negative such as nuPlan's -1)."""
  out = []
  for v in values.tolist():
    if v is None:
      out.append("")
    elif isinstance(v, float):
      out.append("" if (not np.isfinite(v) or v < 0) else str(int(v)) if v == int(v) else str(v))
    elif isinstance(v, int):
      out.append("" if v < 0 else str(v))
    elif isinstance(v, bytes):
      out.append(v.decode("utf-8", "replace"))
    else:
      out.append(str(v))
  return np.asarray(out, dtype=np.str_).reshape(-1)


def _is_id_column(name: str) -> bool:
  return name.endswith("_fid") or name.endswith("_fids") or name == "fid"


def _same_crs(layer_crs: str | None, map_crs: str) -> bool:
  if layer_crs is None or layer_crs.strip() == "":
    return True  # undefined CRS: take the coordinates as they are
  a, b = _EPSG.match(layer_crs), _EPSG.match(map_crs)
  if a and b:
    return a.group(1) == b.group(1)
  return layer_crs.strip().lower() == map_crs.strip().lower()


def _reproject(geometries: np.ndarray, source: str, target: str, where: str) -> np.ndarray:
  try:
    import pyproj
  except ImportError:
    raise MapError(
      f"{where} is stored in {source} but the map's projectedCoordSystem is {target}: install "
      "pyproj (pip install pyproj) to reproject it"
    ) from None
  transformer = pyproj.Transformer.from_crs(source, target, always_xy=True)
  return shapely.transform(
    geometries, lambda xy: np.stack(transformer.transform(xy[:, 0], xy[:, 1]), axis=1)
  )


def _read_meta(path: Path) -> dict[str, str]:
  import pyogrio

  try:
    _, _, _, fields = pyogrio.raw.read(path, layer="meta", read_geometry=False)
    info = pyogrio.read_info(path, layer="meta")
  except Exception as e:  # noqa: BLE001 - GDAL raises several error types for a broken file
    raise MapError(
      f"map {path} has no readable 'meta' table ({type(e).__name__}: {e}): the file is corrupt "
      "or not a nuPlan map; download or generate it again"
    ) from e
  names = [str(n) for n in info["fields"]]
  if "key" not in names or "value" not in names:
    raise MapError(f"map {path}: the 'meta' table has no key/value columns: regenerate the map")
  keys, values = fields[names.index("key")], fields[names.index("value")]
  return {str(k): str(v) for k, v in zip(keys.tolist(), values.tolist(), strict=True)}


def _read_layer(path: Path, name: str, crs: str) -> MapLayer:
  import pyogrio

  where = f"layer {name!r} of map {path}"
  try:
    info = pyogrio.read_info(path, layer=name)
    _, fids, wkb, fields = pyogrio.raw.read(path, layer=name, return_fids=True)
    geometries = shapely.from_wkb(wkb) if wkb is not None else None
  except Exception as e:  # noqa: BLE001 - GDAL/GEOS raise several error types for broken data
    raise MapError(
      f"{where} cannot be read ({type(e).__name__}: {e}): the map is corrupt; download or "
      "generate it again"
    ) from e
  if geometries is None:
    raise MapError(f"{where} has no geometry column: the map is not in nuPlan's format")
  if np.any(shapely.is_missing(geometries)):
    raise MapError(f"{where} has rows without geometry: the map is corrupt; regenerate it")
  if not _same_crs(info.get("crs"), crs):
    geometries = _reproject(geometries, info["crs"], crs, where)
  attributes = {}
  for column, values in zip(info["fields"].tolist(), fields, strict=True):
    values = np.asarray(values)
    attributes[str(column)] = _string_ids(values) if _is_id_column(str(column)) else values
  ids = _string_ids(np.asarray(fids))
  if len(set(ids.tolist())) != len(ids):
    raise MapError(f"{where} has repeated fids: the map is corrupt; regenerate it")
  return MapLayer(name, ids, geometries, attributes)


@dataclasses.dataclass(frozen=True, eq=False)
class NuplanMap:
  """A nuPlan map: the vector layers of one location.

  Attributes:
    location: map location, e.g. "us-ma-boston".
    version: map version folder, e.g. "9.12.1817".
    path: the map.gpkg file.
    crs: the projected CRS of the geometry (`meta.projectedCoordSystem`).
    layers: layer name -> layer (all of `REQUIRED_LAYERS`, those of `OPTIONAL_LAYERS` present).
  """

  location: str
  version: str
  path: Path
  crs: str
  layers: Mapping[str, MapLayer]

  def layer(self, name: str) -> MapLayer:
    """One layer.

    Raises:
      MapError: the map has no such layer.
    """
    if name not in self.layers:
      raise MapError(
        f"map {self.location} ({self.path}) has no layer {name!r} (layers: {sorted(self.layers)})"
      )
    return self.layers[name]

  def ids_within(self, layer: str, point: Sequence[float], radius: float) -> np.ndarray:
    """(R,) str ids of `layer` objects within `radius` m of `point` (x, y)."""
    return self.layer(layer).ids_within(point, radius)

  def objects_within(
    self, point: Sequence[float], radius: float, layers: Iterable[str] = REQUIRED_LAYERS
  ) -> dict[str, np.ndarray]:
    """Layer name -> ids of its objects within `radius` m of `point` (nuPlan's proximal query)."""
    return {name: self.ids_within(name, point, radius) for name in layers if name in self.layers}

  def contains_xy(self, layer: str, xy: np.ndarray) -> np.ndarray:
    """(N,) bool: which (N, 2) points lie in some geometry of `layer` (vectorized)."""
    return self.layer(layer).contains_xy(xy)

  @functools.cached_property
  def drivable_area(self) -> Any:
    """Union of `DRIVABLE_LAYERS` (those present), prepared for point tests."""
    parts = [self.layers[n].geometries for n in DRIVABLE_LAYERS if n in self.layers]
    polygons = np.concatenate(parts) if parts else np.zeros((0,), dtype=object)
    polygons = polygons[shapely.get_type_id(polygons) >= 3]  # polygons and multipolygons only
    geometry = shapely.union_all(polygons) if polygons.size else shapely.Polygon()
    shapely.prepare(geometry)
    return geometry

  def in_drivable_area(self, xy: np.ndarray) -> np.ndarray:
    """(N,) bool: which (N, 2) points lie on the drivable area."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return shapely.contains_xy(self.drivable_area, xy[:, 0], xy[:, 1])

  def union_within(
    self, layers: Iterable[str], point: Sequence[float], radius: float
  ) -> shapely.Geometry:
    """Union of the `layers` geometries within `radius` m of `point` (e.g. PDM's drivable map)."""
    parts = []
    for name in layers:
      layer = self.layer(name)
      parts.extend(layer.geometries[layer.row(i)] for i in layer.ids_within(point, radius))
    return shapely.union_all(np.asarray(parts, dtype=object)) if parts else shapely.Polygon()

  def roadblock_kind(self, roadblock_id: str) -> str:
    """ "lane_group" or "lane_group_connector".

    Raises:
      RouteError: the id is neither.
    """
    if self.layer("lane_groups_polygons").has(roadblock_id):
      return "lane_group"
    if self.layer("lane_group_connectors").has(roadblock_id):
      return "lane_group_connector"
    raise RouteError(
      f"route id {roadblock_id!r} is neither a lane group nor a lane-group connector of map "
      f"{self.location} ({self.path}): the log and the map do not match; check NUPLAN_MAPS_ROOT "
      "and the log's map_location"
    )

  def route_lanes(self, roadblock_ids: Sequence[str]) -> RouteLanes:
    """Lanes and lane connectors of the route `roadblock_ids` (a frame's `roadblock_ids`).

    Raises:
      RouteError: the route is empty or an id is not a roadblock of this map.
    """
    ids = tuple(str(i) for i in roadblock_ids)
    if not ids:
      raise RouteError(
        f"empty route on map {self.location}: the scene has no roadblock_ids; skip it or filter "
        "with has_route=True"
      )
    lanes_layer = self.layer("lanes_polygons")
    connectors_layer = self.layer("lane_connectors")
    lanes, connectors = [], []
    for roadblock in ids:
      if self.roadblock_kind(roadblock) == "lane_group":
        rows = lanes_layer.rows_where("lane_group_fid", roadblock)
        if "lane_index" in lanes_layer.attributes:
          index = np.asarray(lanes_layer.attributes["lane_index"][rows], dtype=np.float64)
          rows = rows[np.argsort(index, kind="stable")]
        lanes.append(tuple(lanes_layer.ids[rows].tolist()))
        connectors.append(())
      else:
        rows = connectors_layer.rows_where("lane_group_connector_fid", roadblock)
        lanes.append(())
        connectors.append(tuple(connectors_layer.ids[rows].tolist()))
    return RouteLanes(ids, tuple(lanes), tuple(connectors))

  def baseline_path(self, lane_or_connector_id: str) -> np.ndarray:
    """Centre line of a lane or lane connector: (M, 2) float64 from `baseline_paths`.

    Raises:
      MapError: no baseline path belongs to the id.
    """
    layer = self.layer("baseline_paths")
    key = str(lane_or_connector_id)
    rows = layer.rows_where("lane_fid", key)
    if rows.size == 0:
      rows = layer.rows_where("lane_connector_fid", key)
    if rows.size == 0:
      raise MapError(
        f"no baseline path of lane or lane connector {key!r} in map {self.location} ({self.path})"
      )
    return shapely.get_coordinates(layer.geometries[rows[0]])[:, :2]

  def lane_connector_polygons(self, lane_connector_ids: Iterable[str]) -> dict[str, Any]:
    """Lane connector id -> polygon (`gen_lane_connectors_scaled_width_polygons`); unknown ids
    are left out, as NAVSIM leaves out traffic lights of connectors missing from the map."""
    layer = self.layer("gen_lane_connectors_scaled_width_polygons")
    column = layer.column("lane_connector_fid")
    wanted = {str(i) for i in lane_connector_ids}
    return {str(c): layer.geometries[k] for k, c in enumerate(column.tolist()) if str(c) in wanted}

  def red_light_lane_connectors(self, traffic_lights: Any) -> dict[str, Any]:
    """Polygons of the lane connectors whose light is red.

    Args:
      traffic_lights: a frame's `TrafficLights`.

    Returns:
      Lane connector id -> polygon, for red lights whose connector the map has.
    """
    return self.lane_connector_polygons(traffic_lights.red_ids())


def read_map_versions(maps_root: str | os.PathLike) -> dict[str, str]:
  """Location -> version from `<maps_root>/nuplan-maps-v1.0.json`.

  Raises:
    MapError: the json is missing or malformed.
  """
  path = Path(maps_root) / f"{NUPLAN_MAP_VERSION}.json"
  try:
    spec = json.loads(path.read_text())
  except FileNotFoundError:
    raise MapError(
      f"{path} does not exist: point {ENV_NUPLAN_MAPS_ROOT} at the nuPlan maps folder (the one "
      "holding nuplan-maps-v1.0.json), or generate the synthetic world's maps"
    ) from None
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise MapError(f"{path} is not readable json ({e}): download the maps again") from e
  if not isinstance(spec, dict):
    raise MapError(f"{path} should map locations to {{'version': ...}}: download it again")
  versions = {}
  for location, entry in spec.items():
    if isinstance(entry, dict) and isinstance(entry.get("version"), str):
      versions[str(location)] = entry["version"]
  return versions


def load_map_file(path: str | os.PathLike, *, location: str = "", version: str = "") -> NuplanMap:
  """Reads one map.gpkg.

  Args:
    path: the GPKG file.
    location: the location it belongs to (for messages and the result).
    version: its version folder.

  Returns:
    The map with all required layers and the optional ones present.

  Raises:
    MapError: the file is missing, corrupt, or lacks a layer or the meta table's CRS.
  """
  import pyogrio

  path = Path(path)
  if not path.is_file():
    raise MapError(
      f"map file {path} does not exist: install the nuPlan maps (nuplan-maps-v1.1) under "
      f"{ENV_NUPLAN_MAPS_ROOT}, or generate the synthetic world's maps"
    )
  try:
    listed = {str(row[0]) for row in pyogrio.list_layers(path)}
  except Exception as e:  # noqa: BLE001 - GDAL raises several error types for a broken file
    raise MapError(
      f"map file {path} is not a readable GeoPackage ({type(e).__name__}: {e}): download or "
      "generate it again"
    ) from e
  missing = [name for name in (*REQUIRED_LAYERS, "meta") if name not in listed]
  if missing:
    raise MapError(f"map file {path} lacks layers {missing}: it is not a complete nuPlan map")
  crs = _read_meta(path).get("projectedCoordSystem")
  if not crs:
    raise MapError(
      f"map file {path}: the meta table has no projectedCoordSystem: regenerate the map"
    )
  names = [*REQUIRED_LAYERS, *(n for n in OPTIONAL_LAYERS if n in listed)]
  layers = {name: _read_layer(path, name, crs) for name in names}
  return NuplanMap(
    location or path.parent.parent.name, version or path.parent.name, path, crs, layers
  )


@functools.lru_cache(maxsize=8)
def _cached_map(maps_root: str, location: str) -> NuplanMap:
  versions = read_map_versions(maps_root)
  if location not in versions:
    raise MapError(
      f"map location {location!r} is not installed: {Path(maps_root) / 'nuplan-maps-v1.0.json'} "
      f"lists {sorted(versions)}; install the nuPlan maps for it under {ENV_NUPLAN_MAPS_ROOT}"
    )
  version = versions[location]
  path = Path(maps_root) / location / version / "map.gpkg"
  return load_map_file(path, location=location, version=version)


def get_map(location: str, maps_root: str | os.PathLike | None = None) -> NuplanMap:
  """The map of a location, opened once per (maps root, location) and cached.

  Args:
    location: a log's `map_location` (aliases such as "las_vegas" accepted).
    maps_root: the maps folder; default `$NUPLAN_MAPS_ROOT`.

  Returns:
    The map.

  Raises:
    DataRootError: no maps root given and `$NUPLAN_MAPS_ROOT` unset.
    MapError: the location is not installed or its file is broken.
  """
  root = Path(maps_root) if maps_root is not None else NavsimPaths.from_env().require_maps()
  return _cached_map(str(root.resolve()), canonical_location(str(location)))


def clear_map_cache() -> None:
  """Forgets the opened maps (after the files on disk changed)."""
  _cached_map.cache_clear()
