"""Our PDM score against outputs recorded from NAVSIM's official code, token by token.

`data/navsim_official/world_<seed>/` each hold a synthetic world in the real formats (the logs of
the compared splits, their maps and stage-two scenes; no sensor blobs), trajectory sets per split,
and what NAVSIM's own code (navsim main 0a380a9 for v2, branch v1.1 3e8291b, nuplan-devkit v1.2)
computed for them: the per-token CSVs and PDM-Closed's trajectory, written by
`tools/navsim_diff.py --keep-fixtures`. Every sub-score must be equal (EP, EC and scores within
1e-6), for v2 with the human filter on and off, v1.1 and two-stage scoring with reactive traffic.

`world_0` is the plain world. The other world stages every scenario family in its test logs,
among them the `human_violations` logs where the recorded human breaks a rule, so that NAVSIM's
human filter changes every sub-score it filters on some tokens; the tests below check that the
fixtures do hold every family and every such change, so that the equality is not vacuous.
"""

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.splits import resolve_split
from drivefuture_jax.data.synthetic import scenarios
from drivefuture_jax.metrics.pdm import metric_cache, simulation, split_caches
from drivefuture_jax.metrics.pdm.split_scoring import COLUMNS, load_predictions, score_predictions

pytestmark = pytest.mark.slow

ROOT = Path(__file__).parent / "data" / "navsim_official"
WORLDS = sorted(p.name for p in ROOT.glob("world_*"))
CASES = [(w, p.name) for w in WORLDS for p in sorted((ROOT / w).glob("official_*"))]
CONTINUOUS = ("ego_progress", "score", "two_frame_extended_comfort")
# The sub-scores NAVSIM's human filter can change (EP and HC never: the human, scored alone,
# always has full progress, and no history comfort is computed for it).
FILTERED = (
  "no_at_fault_collisions",
  "drivable_area_compliance",
  "driving_direction_compliance",
  "traffic_light_compliance",
  "time_to_collision_within_bound",
  "lane_keeping",
)


def _rows(path: Path) -> dict:
  with open(path, newline="") as f:
    return {r["token"]: r for r in csv.DictReader(f)}


def _number(text) -> float:
  return math.nan if text in (None, "") else float(text)


def _config(world: str, name: str) -> dict:
  return json.loads((ROOT / world / name / "config.json").read_text())


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
  """Scores every configuration's trajectory sets once: {(world, config): (config, {set: rows},
  cache root)}."""
  out, works = {}, {}
  for world, name in CASES:
    data = ROOT / world
    cfg = _config(world, name)
    # Configurations of one version and split share their metric caches, as NAVSIM's do.
    where = (world, cfg["version"], cfg["split"])
    if where not in works:
      works[where] = tmp_path_factory.mktemp("_".join(where))
    work = works[where]
    paths = NavsimPaths.of_world(data, work)
    split = resolve_split(data / "openscene" / "splits" / f"{cfg['split']}.yaml", paths)
    sets = {}
    for set_file in sorted((data / cfg["sets"]).glob("*.json")):
      folder = work / name / set_file.stem
      score_predictions(
        split,
        load_predictions(set_file),
        metric="pdms" if cfg["version"] == "v1" else "epdms",
        output_dir=folder,
        paths=paths,
        human_filter="post_fix" if cfg["human_filter"] == "on" else "off",
        progress=False,
        traffic="reactive_idm" if cfg["traffic"] == "reactive" else "log_replay",
      )
      sets[set_file.stem] = _rows(folder / "scores.csv")
    out[world, name] = (cfg, sets, split_caches.cache_root(paths, cfg["version"]))
  return out


@pytest.mark.parametrize("world, name", CASES)
def test_every_sub_score_equals_navsim(scored, world, name):
  cfg, sets, _ = scored[world, name]
  compared = 0
  for set_name, ours in sets.items():
    theirs = _rows(ROOT / world / name / f"{name}_{set_name}.csv")
    assert set(theirs) == set(ours), (set_name, set(theirs) ^ set(ours))
    for token, row in theirs.items():
      for column in COLUMNS[cfg["version"]]:
        a, b = _number(row[column]), _number(ours[token][column])
        where = f"{world} {cfg['name']} {set_name} {token} {column}: NAVSIM {a}, ours {b}"
        if math.isnan(a):
          assert math.isnan(b), where
        else:
          assert b == pytest.approx(a, abs=1e-6 if column in CONTINUOUS else 1e-12), where
        compared += 1
  assert compared >= 100


@pytest.mark.parametrize("world, name", CASES)
def test_pdm_closed_equals_navsim(scored, world, name):
  cfg, _, root = scored[world, name]
  theirs = np.load(ROOT / world / name / f"pdm_closed_{cfg['name']}.npz")
  ours = {}
  for f in root.rglob("*.npz"):
    c = metric_cache.load_metric_cache(f)
    ours[c.token] = simulation.resample_reference(c.pdm_closed_poses, c.timestamp_us)
  assert set(theirs.files) <= set(ours)
  for token in theirs.files:
    np.testing.assert_allclose(ours[token], theirs[token], atol=1e-6, err_msg=token)


def _filter_changes(world: str, on: str, off: str) -> dict:
  """{column: tokens} whose value NAVSIM's filter changed (filter on against off)."""
  changed = {c: set() for c in FILTERED}
  for f in sorted((ROOT / world / on).glob(f"{on}_*.csv")):
    set_name = f.stem[len(on) + 1 :]
    rows_on, rows_off = _rows(f), _rows(ROOT / world / off / f"{off}_{set_name}.csv")
    for token, row in rows_on.items():
      for c in FILTERED:
        if _number(row[c]) != _number(rows_off[token][c]):
          changed[c].add(token)
  return changed


def test_navsim_filter_changed_every_filtered_sub_score_in_the_fixtures():
  # Without tokens where the human fails a sub-score, filter-on equality would test nothing.
  changed = {c: set() for c in FILTERED}
  for world in WORLDS:
    names = {p.name for p in (ROOT / world).glob("official_*")}
    for on, off in (("official_v2_filter_on", "official_v2_filter_off"),
                    ("official_two_stage", "official_two_stage_filter_off")):  # fmt: skip
      if on in names and off in names:
        for c, tokens in _filter_changes(world, on, off).items():
          changed[c] |= tokens
  assert all(len(changed[c]) >= 3 for c in FILTERED), {c: len(t) for c, t in changed.items()}


def test_fixtures_hold_every_scenario_family():
  # A family added to the generator needs its NAVSIM outputs recorded here (tools/navsim_diff.py
  # run --scenarios ... --keep-fixtures).
  compared: dict = {}
  for world, name in CASES:
    labels = scenarios.read_labels(ROOT / world / "openscene", required=False)
    cfg = _config(world, name)
    sets = sorted((ROOT / world / cfg["sets"]).glob("*.json"))
    tokens = set(json.loads(sets[0].read_text()))
    if labels is None:
      compared.setdefault(scenarios.DEFAULT, set()).update(tokens)
      continue
    for token, family in labels.tokens.items():
      if token in tokens:
        compared.setdefault(family, set()).add(token)
  missing = [f for f in scenarios.NAMES if not compared.get(f)]
  assert not missing, f"no recorded NAVSIM outputs for the tokens of {missing}"


def test_fixture_splits_name_only_the_kept_logs():
  for world in WORLDS:
    root = ROOT / world / "openscene"
    for f in (root / "splits" / "scene_filter").glob("*.yaml"):
      data_split = yaml.safe_load((root / "splits" / f.name).read_text())["data_split"]
      for log in yaml.safe_load(f.read_text())["log_names"]:
        assert (root / "navsim_logs" / data_split / f"{log}.pkl").is_file(), (world, log)
