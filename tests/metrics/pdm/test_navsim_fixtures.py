"""Our PDM score against outputs recorded from NAVSIM's official code, token by token.

`data/navsim_official/` holds a synthetic world in the real formats (test and hard logs, their
maps and stage-two scenes; no sensor blobs), seven trajectory sets per split, and what NAVSIM's
own code (navsim main 0a380a9 for v2, branch v1.1 3e8291b, nuplan-devkit v1.2) computed for them:
the per-token CSVs and PDM-Closed's trajectory, written by `tools/navsim_diff.py --keep-fixtures`.
Every sub-score must be equal (EP, EC and scores within 1e-6), for v2 with the human filter on
and off, v1.1 and two-stage scoring with reactive traffic.
"""

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.splits import resolve_split
from drivefuture_jax.metrics.pdm import metric_cache, simulation, split_caches
from drivefuture_jax.metrics.pdm.split_scoring import COLUMNS, load_predictions, score_predictions

pytestmark = pytest.mark.slow

DATA = Path(__file__).parent / "data" / "navsim_official" / "world_0"
CONFIGS = sorted(p.name for p in DATA.glob("official_*"))
CONTINUOUS = ("ego_progress", "score", "two_frame_extended_comfort")


def _rows(path: Path) -> dict:
  with open(path, newline="") as f:
    return {r["token"]: r for r in csv.DictReader(f)}


def _number(text) -> float:
  return math.nan if text in (None, "") else float(text)


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
  """Scores every configuration's trajectory sets once: {config: (config, {set: rows}, root)}."""
  out, works = {}, {}
  for name in CONFIGS:
    cfg = json.loads((DATA / name / "config.json").read_text())
    # Configurations of one version and split share their metric caches, as NAVSIM's do.
    where = (cfg["version"], cfg["split"])
    if where not in works:
      works[where] = tmp_path_factory.mktemp("_".join(where))
    work = works[where]
    paths = NavsimPaths.of_world(DATA, work)
    split = resolve_split(DATA / "openscene" / "splits" / f"{cfg['split']}.yaml", paths)
    sets = {}
    for set_file in sorted((DATA / cfg["sets"]).glob("*.json")):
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
    out[name] = (cfg, sets, split_caches.cache_root(paths, cfg["version"]))
  return out


@pytest.mark.parametrize("name", CONFIGS)
def test_every_sub_score_equals_navsim(scored, name):
  cfg, sets, _ = scored[name]
  compared = 0
  for set_name, ours in sets.items():
    theirs = _rows(DATA / name / f"{name}_{set_name}.csv")
    assert set(theirs) == set(ours), (set_name, set(theirs) ^ set(ours))
    for token, row in theirs.items():
      for column in COLUMNS[cfg["version"]]:
        a, b = _number(row[column]), _number(ours[token][column])
        where = f"{cfg['name']} {set_name} {token} {column}: NAVSIM {a}, ours {b}"
        if math.isnan(a):
          assert math.isnan(b), where
        else:
          assert b == pytest.approx(a, abs=1e-6 if column in CONTINUOUS else 1e-12), where
        compared += 1
  assert compared >= 1000


@pytest.mark.parametrize("name", CONFIGS)
def test_pdm_closed_equals_navsim(scored, name):
  cfg, _, root = scored[name]
  theirs = np.load(DATA / name / f"pdm_closed_{cfg['name']}.npz")
  ours = {}
  for f in root.rglob("*.npz"):
    c = metric_cache.load_metric_cache(f)
    ours[c.token] = simulation.resample_reference(c.pdm_closed_poses, c.timestamp_us)
  assert set(theirs.files) <= set(ours)
  for token in theirs.files:
    np.testing.assert_allclose(ours[token], theirs[token], atol=1e-6, err_msg=token)
