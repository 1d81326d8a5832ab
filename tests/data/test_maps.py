"""nuPlan GPKG map reader against the hand-built map of conftest (known answers)."""

from __future__ import annotations

import json
import shutil
import sys

import hypothesis.strategies as st
import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings

from drivefuture_jax.data import maps
from drivefuture_jax.data.errors import DataRootError, MapError, NavsimDataError, RouteError
from drivefuture_jax.data.logs import TrafficLights
from drivefuture_jax.data.paths import NavsimPaths

from .conftest import write_maps_root, write_tiny_map


@pytest.fixture
def nuplan_map(maps_root):
  maps.clear_map_cache()
  return maps.get_map("us-ma-boston", maps_root)


def test_layers_ids_columns_and_crs(nuplan_map):
  assert nuplan_map.crs == "epsg:32619" and nuplan_map.version == "9.12.1817"
  assert set(maps.REQUIRED_LAYERS) <= set(nuplan_map.layers)
  lanes = nuplan_map.layer("lanes_polygons")
  assert lanes.ids.tolist() == ["11", "12", "21"]
  assert lanes.column("lane_group_fid").tolist() == ["10", "10", "20"]
  assert lanes.value("12", "lane_index") == 0
  baselines = nuplan_map.layer("baseline_paths")
  assert baselines.column("lane_connector_fid").tolist() == ["", "", "", "31"]  # -1 -> unset
  assert nuplan_map.layer("lane_connectors").value("31", "exit_lane_fid") == "11"
  with pytest.raises(MapError, match="no column 'colour'"):
    lanes.column("colour")
  with pytest.raises(MapError, match="no layer 'traffic_lights'"):
    nuplan_map.layer("traffic_lights")


def test_route_lanes_from_roadblock_ids(nuplan_map):
  route = nuplan_map.route_lanes(["10", "30", "20"])
  assert route.lane_ids == (("12", "11"), (), ("21",))  # sorted by lane_index
  assert route.lane_connector_ids == ((), ("31",), ())
  assert route.all_lane_ids() == ("12", "11", "21")
  assert nuplan_map.roadblock_kind("30") == "lane_group_connector"
  with pytest.raises(RouteError, match="'77' is neither"):
    nuplan_map.route_lanes(["10", "77"])
  with pytest.raises(RouteError, match="empty route"):
    nuplan_map.route_lanes([])


def test_objects_within_radius(nuplan_map):
  # (55, -2): lanes 11 and 21 are 5 m away, lane 12 is sqrt(29) = 5.39 m away.
  assert nuplan_map.ids_within("lanes_polygons", (55, -2), 5.2).tolist() == ["11", "21"]
  assert nuplan_map.ids_within("lanes_polygons", (55, -2), 5.4).tolist() == ["11", "12", "21"]
  near = nuplan_map.objects_within((54, 0), 1.0)
  assert near["crosswalks"].tolist() == ["42"] and near["intersections"].tolist() == ["40"]
  assert near["lanes_polygons"].size == 0 and near["walkways"].size == 0
  assert nuplan_map.ids_within("carpark_areas", (500, 500), 10).size == 0


def test_points_in_polygons_vectorized(nuplan_map):
  xy = np.array([(10, -2), (10, 2), (55, 0), (200, 0), (10, -15), (10, 7)])
  np.testing.assert_array_equal(
    nuplan_map.contains_xy("lanes_polygons", xy), [True, True, False, False, False, False]
  )
  np.testing.assert_array_equal(
    nuplan_map.in_drivable_area(xy), [True, True, True, False, True, False]
  )
  np.testing.assert_array_equal(
    nuplan_map.contains_xy("walkways", xy), [False, False, False, False, False, True]
  )
  point_index, ids = nuplan_map.layer("lanes_polygons").ids_at(xy)
  assert point_index.tolist() == [0, 1] and ids.tolist() == ["11", "12"]
  rng = np.random.default_rng(0)
  many = rng.uniform([-10, -25], [120, 10], size=(2000, 2))
  inside = nuplan_map.contains_xy("lanes_polygons", many)
  in_box = lambda p, x0, x1, y0, y1: (
    (p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 1] > y0) & (p[:, 1] < y1)
  )
  expected = in_box(many, 0, 50, -4, 4) | in_box(many, 60, 110, -4, 0)
  np.testing.assert_array_equal(inside, expected)


def test_baseline_paths_and_red_light_connectors(nuplan_map):
  np.testing.assert_allclose(nuplan_map.baseline_path("11"), [[0, -2], [25, -2], [50, -2]])
  np.testing.assert_allclose(nuplan_map.baseline_path("31"), [[50, -2], [60, -2]])
  with pytest.raises(MapError, match="no baseline path"):
    nuplan_map.baseline_path("99")
  lights = TrafficLights(np.array(["31", "99"]), np.array([True, True]))
  red = nuplan_map.red_light_lane_connectors(lights)
  assert list(red) == ["31"] and red["31"].equals(shapely.box(50, -4, 60, 0))
  pdm = nuplan_map.union_within(maps.PDM_DRIVABLE_LAYERS, (0, 0), 30)
  assert pdm.contains(shapely.Point(10, 0)) and pdm.contains(shapely.Point(10, -15))
  assert not pdm.contains(shapely.Point(80, 0))  # lane group 20 is farther than 30 m


def test_maps_are_cached_per_location_and_aliases(maps_root, tmp_path):
  maps.clear_map_cache()
  a = maps.get_map("us-ma-boston", maps_root)
  assert maps.get_map("us-ma-boston", str(maps_root)) is a
  vegas_root = write_maps_root(tmp_path / "vegas", "us-nv-las-vegas-strip", "9.15.1915")
  assert maps.get_map("las_vegas", vegas_root).location == "us-nv-las-vegas-strip"


def test_map_errors_name_the_file_and_fix(maps_root, tmp_path, monkeypatch):
  maps.clear_map_cache()
  with pytest.raises(MapError, match="'sg-one-north' is not installed"):
    maps.get_map("sg-one-north", maps_root)
  with pytest.raises(MapError, match="nuplan-maps-v1.0.json does not exist"):
    maps.get_map("us-ma-boston", tmp_path)
  monkeypatch.delenv("NUPLAN_MAPS_ROOT", raising=False)
  with pytest.raises(DataRootError, match="NUPLAN_MAPS_ROOT is not set"):
    maps.get_map("us-ma-boston")
  broken = tmp_path / "broken"
  shutil.copytree(maps_root, broken)
  (broken / "us-ma-boston" / "9.12.1817" / "map.gpkg").unlink()
  with pytest.raises(MapError, match=r"map.gpkg does not exist: install the nuPlan maps"):
    maps.get_map("us-ma-boston", broken)
  (broken / "nuplan-maps-v1.0.json").write_text("{not json")
  with pytest.raises(MapError, match="not readable json"):
    maps.get_map("us-ma-boston", broken)
  partial = write_tiny_map(tmp_path / "partial.gpkg", skip_layers=("walkways",))
  with pytest.raises(MapError, match=r"lacks layers \['walkways'\]"):
    maps.load_map_file(partial)
  assert issubclass(MapError, NavsimDataError)


def test_layer_crs_other_than_meta_needs_pyproj(tmp_path, monkeypatch):
  path = write_tiny_map(tmp_path / "utm18.gpkg", crs_meta="epsg:32618")
  monkeypatch.setitem(sys.modules, "pyproj", None)
  with pytest.raises(MapError, match="stored in EPSG:32619.*install pyproj"):
    maps.load_map_file(path)


def test_maps_root_from_environment(maps_root, monkeypatch):
  maps.clear_map_cache()
  monkeypatch.setenv("NUPLAN_MAPS_ROOT", str(maps_root))
  assert NavsimPaths.from_env().require_maps() == maps_root
  assert maps.get_map("us-ma-boston").location == "us-ma-boston"
  assert json.loads((maps_root / "nuplan-maps-v1.0.json").read_text())["us-ma-boston"]


@pytest.fixture(scope="module")
def good_map_bytes(tmp_path_factory):
  return write_tiny_map(tmp_path_factory.mktemp("fuzz") / "map.gpkg").read_bytes()


@settings(
  max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
  cut=st.integers(0, 300_000),
  flips=st.lists(st.tuples(st.integers(0, 300_000), st.integers(0, 255)), max_size=30),
  junk=st.binary(max_size=64),
)
def test_fuzz_corrupt_gpkg_raises_only_map_errors(tmp_path, good_map_bytes, cut, flips, junk):
  data = bytearray(good_map_bytes)
  for position, value in flips:
    data[position % len(data)] = value
  blob = bytes(data[: max(cut, 1)]) + junk if cut < len(data) else bytes(data)
  path = tmp_path / "fuzz.gpkg"
  path.write_bytes(blob)
  try:
    loaded = maps.load_map_file(path)
  except MapError:
    return
  try:  # a map whose damage missed the read still answers queries, or raises ours
    loaded.route_lanes(["10", "30"])
    loaded.in_drivable_area(np.array([[10.0, 0.0]]))
  except NavsimDataError:
    pass
