"""Human-violation families of the synthetic world: in each, the recorded human trajectory (the
logged ego poses written to the log pickles, read back here without the generator's own check)
breaks its PDM rule in the 4 s future of every labelled token, and nothing else goes wrong; the
families are off unless asked for (the default world's bytes are held by test_scenarios)."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import shapely

from drivefuture_jax.data.synthetic import __main__ as cli
from drivefuture_jax.data.synthetic import scenarios, traffic, violations
from drivefuture_jax.data.synthetic.geometry import box_polygons
from drivefuture_jax.data.synthetic.world import LOCATION_BY_NAME, build_world

SEED = 0
FRAMES = 18
FUTURE = 8


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
  """6 test logs of 18 frames, one per violation family, written through the command line."""
  out = tmp_path_factory.mktemp("violations")
  argv = ["--out", str(out), "--logs", "6", "--test-logs", "6", "--hard-logs", "0"]
  argv += ["--seed", str(SEED), "--frames-per-log", str(FRAMES), "--image-size", "32x18"]
  assert cli.main([*argv, "--scenarios", "human_violations"]) == 0
  return out


def _ego(frame: dict) -> tuple:
  t, (w, _, _, z) = frame["ego2global_translation"], frame["ego2global_rotation"]
  return float(t[0]), float(t[1]), float(2.0 * np.arctan2(z, w))


def _speed(frame: dict) -> float:
  return float(np.hypot(*frame["ego_dynamic_state"][:2]))


def _centre(pose) -> np.ndarray:
  x, y, yaw = pose
  d = traffic.EGO_REAR_AXLE_TO_CENTER
  return np.array([x + np.cos(yaw) * d, y + np.sin(yaw) * d])


def _boxes(frame: dict) -> list:
  """(track, name, global polygon, speed) of every annotated object."""
  anns = frame["anns"]
  x, y, yaw = _ego(frame)
  out = []
  for box, name, vel, track in zip(
    anns["gt_boxes"], anns["gt_names"], anns["gt_velocity_3d"], anns["track_tokens"], strict=True
  ):
    gx = x + np.cos(yaw) * box[0] - np.sin(yaw) * box[1]
    gy = y + np.sin(yaw) * box[0] + np.cos(yaw) * box[1]
    poly = box_polygons(gx, gy, yaw + box[6], box[3], box[4])
    out.append((track, name, poly, float(np.hypot(*vel[:2]))))
  return out


def _cases(root: Path, family: str):
  """(frames, label, labelled frame indices, world) of every log of a family."""
  labels = scenarios.read_labels(root / "openscene")
  out = []
  for p in sorted((root / "openscene" / "navsim_logs").glob("*/*.pkl")):
    label = labels.logs[p.stem]
    if label["family"] != family:
      continue
    frames = pickle.loads(p.read_bytes())
    index = {f["token"]: k for k, f in enumerate(frames)}
    ks = sorted(index[t] for t, fam in labels.tokens.items() if t in index)
    assert ks and all(labels.tokens[frames[k]["token"]] == family for k in ks)
    world = build_world(LOCATION_BY_NAME[frames[0]["map_location"]], SEED)
    out.append((frames, label, ks, world))
  assert out, f"no {family} log"
  return out


def _in_every_future(ks, hits) -> None:
  hits = set(hits)
  assert hits, "the violation never happens"
  for k in ks:
    assert hits & set(range(k + 1, k + FUTURE + 1)), f"token at frame {k} does not see it"


def _red_light_frames(frames, world) -> list:
  out = []
  for k, f in enumerate(frames):
    ego = traffic.ego_polygon(_ego(f))
    for c, red in f["traffic_lights"]:
      e = world.elements[int(c)]
      poly = shapely.LineString(e.centerline).buffer(e.width / 2.0, cap_style="flat")
      if red and ego.intersects(poly):
        out.append(k)
        break
  return out


def _oncoming_frames(frames, world) -> list:
  out = []
  for k, f in enumerate(frames):
    x, y, yaw = _ego(f)
    centre = shapely.Point(*_centre((x, y, yaw)))
    for e in world.elements.values():
      if e.is_connector:
        continue
      line = shapely.LineString(e.centerline)
      if line.distance(centre) < e.width / 2.0 - 0.1:
        h = np.arctan2(*np.diff(e.centerline[:2], axis=0)[0][::-1])
        if np.cos(h - yaw) < -0.9 and _speed(f) > 6.0:
          out.append(k)
          break
  return out


def _off_road_frames(frames, world) -> list:
  drivable = shapely.union_all(world.layers.layers["drivable_area"][0])
  out = []
  for k, f in enumerate(frames):
    corners = np.asarray(traffic.ego_polygon(_ego(f)).exterior.coords)[:4]
    if max(drivable.distance(shapely.Point(*p)) for p in corners) > 0.2:
      out.append(k)
  return out


def _lane_offset(frame, world) -> float:
  """Distance of the ego box centre from the centre line of the nearest lane of its heading."""
  x, y, yaw = _ego(frame)
  centre = shapely.Point(*_centre((x, y, yaw)))
  best = np.inf
  for e in world.elements.values():
    line = shapely.LineString(e.centerline)
    d = line.distance(centre)
    s = line.project(centre)
    i = min(int(np.searchsorted(e.cum, s)), len(e.cum) - 1)
    i = max(i, 1)
    h = np.arctan2(*(e.centerline[i] - e.centerline[i - 1])[::-1])
    if np.cos(h - yaw) > 0.9:
      best = min(best, d)
  return float(best)


def _wander_frames(frames, world) -> list:
  off = [_lane_offset(f, world) > 0.55 for f in frames]
  out, run = [], []
  for k, o in enumerate([*off, False]):
    if o:
      run.append(k)
    else:
      out += run if len(run) >= 5 else []  # 2 s and longer
      run = []
  return out


def _projected_hits(frames, lead: str) -> list:
  """Frames whose ego box, moved 0.5 or 1 s ahead at its speed, meets the lead there and then."""
  out = []
  for k, f in enumerate(frames[:-2]):
    x, y, yaw = _ego(f)
    for step in (1, 2):
      moved = (x + np.cos(yaw) * _speed(f) * 0.5 * step, y + np.sin(yaw) * _speed(f) * 0.5 * step)
      lead_box = [p for t, _, p, _ in _boxes(frames[k + step]) if t == lead]
      if lead_box and traffic.ego_polygon((*moved, yaw)).intersects(lead_box[0]):
        out.append(k)
        break
  return out


def _contacts(frames, label) -> tuple[list, list]:
  """(frames touching a staged standing car, frames touching anything else)."""
  staged = set(label["tracks"]) if label["family"] == "contact" else set()
  touch, other = [], []
  for k, f in enumerate(frames):
    ego = traffic.ego_polygon(_ego(f))
    for track, _, poly, speed in _boxes(f):
      if ego.intersects(poly):
        (touch if track in staged and speed == 0.0 else other).append(k)
  return touch, other


def test_human_violations_parses_to_the_six_families_and_all_stays_foresight():
  assert scenarios.parse_scenarios("human_violations") == violations.VIOLATIONS
  assert scenarios.parse_scenarios("all") == scenarios.FAMILIES
  assert set(violations.RULES) == set(violations.VIOLATIONS)
  assert scenarios.NAMES[: 1 + len(scenarios.FAMILIES)] == ("default", *scenarios.FAMILIES)
  with pytest.raises(ValueError, match="human_violations"):
    scenarios.parse_scenarios("speeding")


def test_every_family_of_violations_can_be_staged_in_every_world():
  for loc in LOCATION_BY_NAME.values():
    w = build_world(loc, SEED)
    assert all(scenarios.can_stage(f, w) for f in violations.VIOLATIONS), loc.name


def test_labels_name_the_rule_and_the_violation_frames(world):
  labels = scenarios.read_labels(world / "openscene")
  assert labels.families == violations.VIOLATIONS
  assert sorted(v["family"] for v in labels.logs.values()) == sorted(violations.VIOLATIONS)
  for label in labels.logs.values():
    assert label["rule"] == violations.RULES[label["family"]]
    assert label["event_frame"] == label["violation_frames"][0]


@pytest.mark.parametrize("family", violations.VIOLATIONS)
def test_the_human_breaks_the_rule_in_the_future_of_every_labelled_token(world, family):
  for frames, label, ks, w in _cases(world, family):
    touch, other = _contacts(frames, label)
    assert not other, f"the human touches something else at frames {other}"
    if family == "red_light_run":
      hits = _red_light_frames(frames, w)
    elif family == "oncoming_pass":
      hits = _oncoming_frames(frames, w)
    elif family == "edge_clip":
      hits = _off_road_frames(frames, w)
    elif family == "tailgate":
      hits = _projected_hits(frames, label["tracks"][0])
    elif family == "contact":
      hits = touch
    else:
      hits = _wander_frames(frames, w)
    _in_every_future(ks, hits)


def test_a_family_breaks_only_its_own_rule_where_that_is_checkable(world):
  # A clean log on the other counts: no red light run, no off-road corner outside the families
  # that need one (a pass or a wander can brush the lane line, not the road edge).
  for family in ("oncoming_pass", "lane_wander", "tailgate", "contact"):
    for frames, _, _, w in _cases(world, family):
      assert not _red_light_frames(frames, w), family
      if family != "contact":
        assert not _off_road_frames(frames, w), family


def test_swerve_offsets_are_smooth_and_return_to_the_lane():
  sw = traffic.EgoSwerve(start=10.0, ramp_in=20.0, hold=5.0, ramp_out=15.0, offset=-1.2)
  assert sw.end == 50.0
  assert sw.at(9.0) == (0.0, 0.0, 0.0) and sw.at(51.0) == (0.0, 0.0, 0.0)
  assert sw.at(32.0) == (-1.2, 0.0, 0.0)
  s = np.linspace(0.0, 60.0, 60001)
  d, d1, d2 = np.array([sw.at(x) for x in s]).T
  ds = s[1] - s[0]
  np.testing.assert_allclose(np.gradient(d, ds), d1, atol=1e-3)
  np.testing.assert_allclose(np.gradient(d1, ds), d2, atol=2e-3)
  assert np.max(np.abs(np.diff(d1))) < 1e-3  # no kinks: the heading turns smoothly
  total = traffic.swerve_offset((sw, traffic.EgoSwerve(60.0, 5.0, 0.0, 5.0, 0.5)), 65.0)
  assert total == pytest.approx((0.5, 0.0, 0.0))
