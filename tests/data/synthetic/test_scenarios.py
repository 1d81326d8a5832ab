"""Scenario families of the synthetic world: each stages its event in the 4 s future of its
labelled tokens (checked on the written logs, not on the generator's own check), the labels
round-trip, --scenarios parses, and the default world keeps the bytes it had before them."""

from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import shapely

from drivefuture_jax.data import synthetic
from drivefuture_jax.data.synthetic import __main__ as cli
from drivefuture_jax.data.synthetic import generator, scenarios
from drivefuture_jax.data.synthetic.traffic import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER
from drivefuture_jax.data.synthetic.world import LOCATION_BY_NAME, build_world

SEED = 0
FRAMES = 18
SIZE = (64, 36)
FRAME_S = 0.5
DEFAULT_WORLD_SHA256 = "ba9c29da57f3f949e3087e62c9b84b106a19666f4c2d0f5089f0cee44c35520d"
"""Every file but the maps (GPKG embeds write times) of `_tiny_default_world`, as the generator
wrote them before scenario families existed (commit 01f7851)."""


def _tiny_default_world(out: Path) -> Path:
  generator.generate(
    out,
    num_logs=2,
    seed=11,
    image_size=SIZE,
    frames_per_log=FRAMES,
    num_hard_logs=1,
    groups_per_log=1,
    pairs_per_group=1,
  )
  return out


def _hash(root: Path) -> str:
  h = hashlib.sha256()
  for p in sorted(root.rglob("*")):
    if p.is_file() and p.relative_to(root).parts[0] != "maps":
      h.update(str(p.relative_to(root)).encode())
      h.update(p.read_bytes())
  return h.hexdigest()


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
  """7 logs (5 train: one per family; 2 test), written through the command line."""
  out = tmp_path_factory.mktemp("scenarios")
  argv = ["--out", str(out), "--logs", "7", "--hard-logs", "0", "--seed", str(SEED)]
  argv += ["--frames-per-log", str(FRAMES), "--image-size", "64x36", "--scenarios", "all"]
  assert cli.main(argv) == 0
  return out


def _logs(root: Path) -> dict:
  return {
    p.stem: pickle.loads(p.read_bytes())
    for p in sorted((root / "openscene" / "navsim_logs").glob("*/*.pkl"))
  }


def _ego(frame: dict) -> tuple:
  t, (w, _, _, z) = frame["ego2global_translation"], frame["ego2global_rotation"]
  return float(t[0]), float(t[1]), float(2.0 * np.arctan2(z, w))


def _track(frame: dict, track: str) -> tuple | None:
  """(global x, global y, x and y in the ego frame, speed) of a track, or None."""
  anns = frame["anns"]
  if track not in anns["track_tokens"]:
    return None
  i = anns["track_tokens"].index(track)
  lx, ly = (float(v) for v in anns["gt_boxes"][i, :2])
  x, y, yaw = _ego(frame)
  gx = x + np.cos(yaw) * lx - np.sin(yaw) * ly
  gy = y + np.sin(yaw) * lx + np.cos(yaw) * ly
  return gx, gy, lx, ly, float(np.hypot(*anns["gt_velocity_3d"][i, :2]))


def _cases(root: Path, family: str):
  """(frames, label, labelled frame indices, world) of every log of a family."""
  labels = scenarios.read_labels(root / "openscene")
  logs = _logs(root)
  out = []
  for name, label in labels.logs.items():
    if label["family"] != family:
      continue
    frames = logs[name]
    index = {f["token"]: k for k, f in enumerate(frames)}
    ks = sorted(index[t] for t, fam in labels.tokens.items() if t in index)
    assert ks and all(labels.tokens[frames[k]["token"]] == family for k in ks)
    world = build_world(LOCATION_BY_NAME[frames[0]["map_location"]], SEED)
    out.append((frames, label, ks, world))
  assert out, f"no {family} log"
  return out


def _lane_distance(world, lane: int, x: float, y: float) -> float:
  return shapely.LineString(world.elements[lane].centerline).distance(shapely.Point(x, y))


def _max_ego_decel(frames, k: int) -> float:
  speed = [f["ego_dynamic_state"][0] for f in frames[k : k + scenarios.FUTURE_FRAMES + 1]]
  return float(max(-np.diff(speed) / FRAME_S))


def test_scenarios_parse_and_unknown_names_list_the_valid_ones():
  assert scenarios.parse_scenarios(None) is None and scenarios.parse_scenarios(" ") is None
  assert scenarios.parse_scenarios("cut_in, lead_brake,cut_in") == ("cut_in", "lead_brake")
  assert scenarios.parse_scenarios("all,default") == (*scenarios.FAMILIES, "default")
  with pytest.raises(ValueError, match="unknown scenario family 'brake'.*lead_brake.*merge_gap"):
    scenarios.parse_scenarios("lead_brake,brake")


def test_cli_rejects_unknown_family_with_the_valid_names(capsys):
  with pytest.raises(SystemExit):
    cli.main(["--out", "/nonexistent", "--scenarios", "nope"])
  err = capsys.readouterr().err
  assert "unknown scenario family 'nope'" in err and "red_on_approach" in err


def test_default_world_keeps_its_bytes(tmp_path):
  root = _tiny_default_world(tmp_path)
  assert not (root / "openscene" / scenarios.LABELS_FILE).exists()
  assert _hash(root) == DEFAULT_WORLD_SHA256


def test_default_logs_in_a_mix_are_the_plain_logs(tmp_path):
  plan = synthetic.plan_logs(2, 0)[1]
  plain = synthetic.write_log(tmp_path / "a", SEED, plan, FRAMES, SIZE)
  mixed = synthetic.write_log(tmp_path / "b", SEED, plan, FRAMES, SIZE, scenario="default")
  path = Path("openscene/navsim_logs", plan.data_split, f"{plain.log_name}.pkl")
  assert (tmp_path / "a" / path).read_bytes() == (tmp_path / "b" / path).read_bytes()
  assert plain.scenario is None
  assert mixed.scenario["family"] == "default"
  assert list(mixed.scenario["tokens"]) == list(plain.tokens[3 : FRAMES - 8])
  staged = synthetic.write_log(tmp_path / "c", SEED, plan, FRAMES, SIZE, scenario="lead_brake")
  assert not set(staged.tokens) & set(plain.tokens)  # a stream of its own: no shared tokens


def test_labels_round_trip_and_cover_the_event_window(world):
  labels = scenarios.read_labels(world / "openscene")
  assert labels.families == scenarios.FAMILIES
  logs = _logs(world)
  assert set(labels.logs) == set(logs)
  assert sorted(v["family"] for v in labels.logs.values()) == sorted(
    [*scenarios.FAMILIES, "lead_brake", "cut_in"]
  )
  for name, label in labels.logs.items():
    tokens = [f["token"] for f in logs[name]]
    e = label["event_frame"]
    window = range(max(3, e - 6), e)
    assert [t for t in tokens if t in labels.tokens] == [tokens[k] for k in window], name
  assert scenarios.read_labels(world / "openscene" / scenarios.LABELS_FILE) == labels


def test_malformed_or_missing_labels_name_the_file(tmp_path):
  assert scenarios.read_labels(tmp_path, required=False) is None
  path = tmp_path / scenarios.LABELS_FILE
  with pytest.raises(scenarios.ScenarioLabelError, match=f"{path} does not exist"):
    scenarios.read_labels(tmp_path)
  path.write_text("{not json")
  with pytest.raises(scenarios.ScenarioLabelError, match=f"{path} is not valid JSON"):
    scenarios.read_labels(tmp_path)
  scenarios.write_labels(tmp_path, ("lead_brake",), {}, {"ab": "lead_brake"})
  assert scenarios.read_labels(tmp_path).tokens == {"ab": "lead_brake"}
  body = json.loads(path.read_text())
  body["tokens"]["ab"] = "speeding"
  path.write_text(json.dumps(body))
  with pytest.raises(scenarios.ScenarioLabelError, match="token ab has unknown family 'speeding'"):
    scenarios.read_labels(tmp_path)


def test_lead_brake_the_lead_brakes_hard_in_the_future_of_each_labelled_token(world):
  for frames, label, ks, _ in _cases(world, "lead_brake"):
    lead = label["tracks"][0]
    for k in ks:
      now = _track(frames[k], lead)
      assert now is not None and now[2] > 0 and now[4] > 3.0  # ahead, moving
      speed = [_track(f, lead)[4] for f in frames[k : k + 9]]
      assert max(-np.diff(speed) / FRAME_S) > 4.0, k  # brakes harder than 4 m/s^2
      assert _max_ego_decel(frames, k) > 1.0


def test_cut_in_the_car_beside_moves_into_the_ego_lane_ahead(world):
  for frames, label, ks, w in _cases(world, "cut_in"):
    car = label["tracks"][0]
    track = [_track(f, car) for f in frames]
    dist = [_lane_distance(w, label["lane"], t[0], t[1]) for t in track]
    for k in ks:
      assert track[k][2] > 0 and dist[k] > 2.0, k  # ahead in the next lane now
      assert min(dist[k + 1 : k + 9]) < dist[k] - 0.5  # moving over within 4 s
      assert _max_ego_decel(frames, k) > 1.0
    e = label["event_frame"]
    assert any(t[2] > 0 and d < 0.5 for t, d in zip(track[e:], dist[e:], strict=True))  # in it


def test_ped_stepout_a_standing_pedestrian_beside_a_parked_car_crosses_the_ego_lane(world):
  for frames, label, ks, w in _cases(world, "ped_stepout"):
    ped = label["tracks"][0]
    for k in ks:
      gx, gy, lx, _, speed = _track(frames[k], ped)
      assert speed == 0.0 and lx > 0 and _lane_distance(w, label["lane"], gx, gy) > 2.0
      anns = frames[k]["anns"]
      parked = [
        np.hypot(*(b[:2] - anns["gt_boxes"][anns["track_tokens"].index(ped), :2]))
        for b, n, v in zip(anns["gt_boxes"], anns["gt_names"], anns["gt_velocity_3d"], strict=True)
        if n == "vehicle" and not v.any()
      ]
      assert min(parked) < 4.0  # a standing vehicle right beside it
      future = [_track(f, ped) for f in frames[k + 1 : k + 9]]
      assert any(t[2] > 0 and _lane_distance(w, label["lane"], t[0], t[1]) < 1.5 for t in future)
      assert _max_ego_decel(frames, k) > 1.0


def test_red_on_approach_the_light_turns_red_and_the_ego_stops_before_the_line(world):
  for frames, label, ks, w in _cases(world, "red_on_approach"):
    c = label["connector"]
    red = [dict(f["traffic_lights"]).get(c) for f in frames]
    lane = w.elements[label["lane"]]
    end = lane.centerline[-1]
    tangent = lane.centerline[-1] - lane.centerline[-2]
    tangent /= np.linalg.norm(tangent)
    first_red = red.index(True)
    for k in ks:
      assert red[k] is False, k  # green or yellow now
      assert _max_ego_decel(frames, k) > 1.0
    assert any(first_red <= k + 8 for k in ks)  # red within the future of some tokens
    for f, is_red in zip(frames, red, strict=True):
      x, y, yaw = _ego(f)
      front = np.array([x, y]) + (EGO_REAR_AXLE_TO_CENTER + EGO_LENGTH / 2) * np.array(
        [np.cos(yaw), np.sin(yaw)]
      )
      if is_red:
        assert (front - end) @ tangent < 0.5  # never past the stop line on red


def test_merge_gap_the_car_behind_takes_the_merge_first(world):
  for frames, label, ks, _ in _cases(world, "merge_gap"):
    other = label["tracks"][0]
    for k in ks:
      assert _track(frames[k], other)[2] < 0.0, k  # behind the ego now
      assert _max_ego_decel(frames, k) > 1.0
    assert _track(frames[-1], other)[2] > 0.0  # ahead of it at the end


def test_every_family_can_be_staged_in_some_world():
  worlds = [build_world(loc, SEED) for loc in synthetic.LOCATIONS]
  for family in scenarios.FAMILIES:
    assert any(scenarios.can_stage(family, w) for w in worlds), family
