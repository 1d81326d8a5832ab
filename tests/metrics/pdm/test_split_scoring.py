"""Scoring given trajectories on the synthetic world (conftest.py's session fixtures), the
command line, and two-stage splits end to end."""

import csv
import json

import numpy as np
import pytest

import evaluate as evaluate_cli
from drivefuture_jax.data.splits import resolve_split
from drivefuture_jax.metrics import submission
from drivefuture_jax.metrics.pdm import scorer as pdm_scorer
from drivefuture_jax.metrics.pdm import split_caches, split_scoring
from tests.metrics.pdm.synthetic_world import scene_predictions


def _env(monkeypatch, paths):
  monkeypatch.setenv("OPENSCENE_DATA_ROOT", str(paths.openscene_data_root))
  monkeypatch.setenv("NUPLAN_MAPS_ROOT", str(paths.nuplan_maps_root))
  monkeypatch.setenv("NAVSIM_EXP_ROOT", str(paths.navsim_exp_root))


def _read_csv(path):
  with open(path, newline="") as f:
    reader = csv.DictReader(f)
    return reader.fieldnames, list(reader)


def test_human_trajectory_scores_near_top(human_scores, test_split):
  summary, out = human_scores
  _, loader = test_split
  assert summary["tokens"] == len(loader.tokens) and summary["valid"] == len(loader.tokens)
  _, rows = _read_csv(out / "scores.csv")
  scores = np.array([float(r["score"]) for r in rows])
  assert scores.mean() > 0.9, scores
  assert scores.min() > 0.7, scores
  # The logged driver keeps its lane, stays on the road and respects the lights.
  for col in ("drivable_area_compliance", "traffic_light_compliance", "no_at_fault_collisions"):
    assert all(float(r[col]) == 1.0 for r in rows), col


def test_constant_velocity_scores_lower(world, test_split, human_scores, tmp_path):
  _, paths = world
  split, loader = test_split
  cv = split_scoring.score_predictions(
    split,
    scene_predictions(loader, "cv"),
    metric="epdms",
    output_dir=tmp_path,
    paths=paths,
    progress=False,
  )
  assert cv["score"] < human_scores[0]["score"] - 0.1, (cv["score"], human_scores[0]["score"])


def test_cli_end_to_end_and_resume(world, test_split, tmp_path, monkeypatch):
  _, paths = world
  _, loader = test_split
  _env(monkeypatch, paths)
  pred_file = tmp_path / "preds.json"
  pred_file.write_text(json.dumps({t: p.tolist() for t, p in scene_predictions(loader).items()}))
  out = tmp_path / "out"
  argv = ["--split", "synthetic_test", "--predictions", str(pred_file), "--metric", "epdms"]
  argv += ["--output", str(out), "--workers", "2", "--no-progress"]
  assert evaluate_cli.main(argv) == 0
  header, rows = _read_csv(out / "scores.csv")
  assert header == [
    "token",
    "valid",
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "traffic_light_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "lane_keeping",
    "history_comfort",
    "two_frame_extended_comfort",
    "score",
  ]
  assert sorted(r["token"] for r in rows) == sorted(loader.tokens)
  summary = json.loads((out / "summary.json").read_text())
  assert summary["valid"] == len(loader.tokens) and summary["failed"] == 0
  assert set(summary["metric_cache"]) == {"root", "built", "reused", "rebuilt_stale"}
  # EC pairs each token with the previous frame of its log: only a log's first token lacks it.
  assert sum(r["two_frame_extended_comfort"] == "" for r in rows) == 1
  # One-stage units are the valid tokens, and their mean is the reported score.
  units = split_scoring.unit_scores(out)
  assert sorted(units) == sorted(loader.tokens)
  assert np.mean(list(units.values())) == pytest.approx(summary["score"], rel=1e-12)
  with pytest.raises(FileNotFoundError, match="evaluate into"):
    split_scoring.unit_scores(tmp_path / "nothing")

  # Interrupt: keep half the rows (the last one torn), mark a kept row, and run again.
  keep = rows[: len(rows) // 2]
  keep[0] = {**keep[0], "score": "0.123456"}
  with open(out / "scores.csv", "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=header)
    w.writeheader()
    w.writerows(keep)
    f.write(rows[len(rows) // 2]["token"] + ",True,1.0")
  assert evaluate_cli.main(argv) == 0
  _, resumed = _read_csv(out / "scores.csv")
  assert sorted(r["token"] for r in resumed) == sorted(loader.tokens)
  by_token = {r["token"]: r for r in resumed}
  assert by_token[keep[0]["token"]]["score"] == "0.123456"  # kept, not recomputed
  for r in rows[len(rows) // 2 :]:
    assert float(by_token[r["token"]]["score"]) == pytest.approx(float(r["score"]), abs=1e-12)


def test_cli_reports_bad_predictions(world, tmp_path, monkeypatch, capsys):
  _, paths = world
  _env(monkeypatch, paths)
  bad = tmp_path / "bad.json"
  bad.write_text(json.dumps({"0123456789abcdef": [[0.0, 0.0, 0.0]] * 7}))
  argv = ["--split", "synthetic_test", "--predictions", str(bad), "--output", str(tmp_path / "o")]
  assert evaluate_cli.main(argv) == 2
  err = capsys.readouterr().err
  assert "0123456789abcdef" in err and "(7, 3)" in err


@pytest.mark.parametrize(
  ("poses", "named"),
  [
    (
      [[0.0, 0.0, 0.0]] * 2 + [["hello", 0.0, 0.0]] + [[0.0, 0.0, 0.0]] * 5,
      "'hello' (str) at [2][0]",
    ),
    ([[0.0, 0.0, True]] + [[0.0, 0.0, 0.0]] * 7, "True (bool) at [0][2]"),
    ({"x": 1.0}, "{'x': 1.0} (dict)"),
    ([[0.0, 0.0, 0.0]] * 7 + [None], "None (NoneType) at [7]"),
    ([[0.0, 0.0, 0.0]] * 7 + [[0.0, 0.0]], "rows of lengths [3, 3, 3, 3, 3, 3, 3, 2]"),
  ],
)
def test_cli_reports_non_numeric_poses(world, tmp_path, monkeypatch, capsys, poses, named):
  _, paths = world
  _env(monkeypatch, paths)
  bad = tmp_path / "bad.json"
  bad.write_text(json.dumps({"0123456789abcdef": poses}))
  argv = ["--split", "synthetic_test", "--predictions", str(bad), "--output", str(tmp_path / "o")]
  assert evaluate_cli.main(argv) == 2
  err = capsys.readouterr().err
  assert str(bad) in err and "token 0123456789abcdef" in err and named in err, err
  assert "expected 8 rows of 3 finite numbers [x, y, heading]" in err, err
  assert "could not convert" not in err


def test_cli_reports_missing_and_unused_predictions(
  world, test_split, tmp_path, monkeypatch, capsys
):
  # A hand-written flat split file (data_split + SceneFilter fields) holding 6 tokens.
  _, paths = world
  _, loader = test_split
  _env(monkeypatch, paths)
  chosen, others = loader.tokens[:6], loader.tokens[6:8]
  split_file = tmp_path / "six.yaml"
  split_file.write_text(
    "data_split: synthetic_test\nnum_history_frames: 4\nnum_future_frames: 10\n"
    f"frame_interval: 1\nhas_route: true\ntokens: {json.dumps(chosen)}\n"
  )
  human = scene_predictions(loader)
  given = {t: human[t].tolist() for t in [*chosen[:4], *others]}
  pred_file = tmp_path / "preds.json"
  pred_file.write_text(json.dumps(given))
  out = tmp_path / "out"
  argv = ["--split", str(split_file), "--predictions", str(pred_file), "--output", str(out)]
  assert evaluate_cli.main([*argv, "--no-progress"]) == 0
  captured = capsys.readouterr()
  shown = json.loads(captured.out)
  assert shown["split"] == "six" and shown["tokens"] == 6 and shown["valid"] == 4
  assert shown["missing_predictions"] == 2 and shown["unused_predictions"] == 2
  missing_line = (
    f"warning: 2 of 6 tokens of split six have no prediction in {pred_file} "
    f"(e.g. {chosen[4]}, {chosen[5]})"
  )
  unused_line = (
    f"warning: 2 predictions in {pred_file} are for tokens not in split six "
    f"(e.g. {others[0]}, {others[1]}): ignored"
  )
  # Once when scoring starts, once under the summary.
  assert captured.err.count(missing_line) == 2, captured.err
  assert captured.err.count(unused_line) == 2, captured.err
  assert "the mean scores cover the other 4 tokens only" in captured.err, captured.err
  summary = json.loads((out / "summary.json").read_text())
  assert summary["missing_predictions"] == 2 and summary["unused_predictions"] == 2
  assert summary["missing_prediction_examples"] == chosen[4:]
  assert summary["unused_prediction_examples"] == others
  assert summary["failed_tokens"] == {t: "no prediction" for t in chosen[4:]}
  assert summary["predictions_file"] == str(pred_file)
  _, rows = _read_csv(out / "scores.csv")
  assert {r["token"] for r in rows if r["valid"] == "True"} == set(chosen[:4])
  # Predictions for another split only: said plainly.
  pred_file.write_text(json.dumps({t: human[t].tolist() for t in others}))
  argv[-1] = str(tmp_path / "out2")
  assert evaluate_cli.main([*argv, "--no-progress"]) == 0
  err = capsys.readouterr().err
  assert f"no token of split six has a prediction in {pred_file}" in err, err


def test_coverage_warnings_silent_when_predictions_match():
  cov = split_scoring.prediction_coverage(["a", "b"], {"b": 0, "a": 0})
  assert cov == {
    "missing_predictions": 0,
    "missing_prediction_examples": [],
    "unused_predictions": 0,
    "unused_prediction_examples": [],
  }
  assert split_scoring.coverage_warnings({"split": "s", "tokens": 2, **cov}) == []
  cov = split_scoring.prediction_coverage(["a", "b"], ["b", "z"])
  lines = split_scoring.coverage_warnings({"split": "s", "tokens": 2, **cov})
  assert lines == [
    "warning: 1 of 2 tokens of split s has no prediction (e.g. a): not scored (invalid rows, "
    "listed in summary.json's failed_tokens); the mean scores cover the other 1 token only",
    "warning: 1 prediction is for tokens not in split s (e.g. z): ignored",
  ]


def test_submission_pickle_predictions(tmp_path, test_split):
  _, loader = test_split
  preds = scene_predictions(loader)
  team = {k: "x" for k in submission.TEAM_FIELDS}
  path = tmp_path / "submission.pkl"
  submission.write_submission(path, team=team, predictions=preds)
  loaded = split_scoring.load_predictions(path)
  assert sorted(loaded) == sorted(preds)
  for t in preds:
    np.testing.assert_allclose(loaded[t], preds[t], atol=1e-5)


def test_v1_and_v2_columns(world, test_split, tmp_path):
  _, paths = world
  split, loader = test_split
  preds = scene_predictions(loader)
  s1 = split_scoring.score_predictions(
    split, preds, metric="pdms", output_dir=tmp_path / "v1", paths=paths, progress=False
  )
  header, rows = _read_csv(tmp_path / "v1" / "scores.csv")
  assert header == [
    "token",
    "valid",
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "comfort",
    "score",
  ]
  assert s1["version"] == "v1" and s1["valid"] == len(loader.tokens)
  assert (paths.navsim_exp_root / "metric_cache" / "v1").is_dir()
  # PDMS = NC * DAC * (5 EP + 5 TTC + 2 C) / 12, row by row.
  for r in rows:
    f = {k: float(v) for k, v in r.items() if k not in ("token", "valid")}
    expect = (
      f["no_at_fault_collisions"]
      * f["drivable_area_compliance"]
      * (5 * f["ego_progress"] + 5 * f["time_to_collision_within_bound"] + 2 * f["comfort"])
      / 12
    )
    assert f["score"] == pytest.approx(expect, abs=1e-12)


def test_two_stage_split_end_to_end(world, tmp_path):
  _, paths = world
  split = resolve_split("synthetic_hard_two_stage", paths)
  loader = split.scene_loader(paths, sensors=False)
  preds = scene_predictions(loader)
  summary = split_scoring.score_predictions(
    split, preds, metric="epdms", output_dir=tmp_path, paths=paths, progress=False
  )
  header, rows = _read_csv(tmp_path / "scores.csv")
  assert header[-5:] == list(split_scoring.TWO_STAGE_COLUMNS)
  assert summary["valid"] == len(loader.tokens)
  assert summary["two_stage"]["groups"] == len(split.two_stage_mapping.groups)
  # Two-stage EC is always defined, and a pair shares it.
  by_token = {r["token"]: r for r in rows}
  for g in split.two_stage_mapping.groups:
    pairs = [(g.original_token, g.previous_token), *g.synthetic_pairs]
    for a, b in pairs:
      assert by_token[a]["two_frame_extended_comfort"] != ""
      assert by_token[a]["two_frame_extended_comfort"] == by_token[b]["two_frame_extended_comfort"]
  # Recompute the combined score from the CSV with an independent loop.
  vals = []
  for g in split.two_stage_mapping.groups:
    total = 0.0
    for s1, side in ((g.original_token, 0), (g.previous_token, 1)):
      e = np.array([float(by_token[s1]["endpoint_x"]), float(by_token[s1]["endpoint_y"])])
      s2 = [p[side] for p in g.synthetic_pairs]
      d2 = np.array(
        [
          (float(by_token[t]["start_point_x"]) - e[0]) ** 2
          + (float(by_token[t]["start_point_y"]) - e[1]) ** 2
          for t in s2
        ]
      )
      w = np.exp(-d2 / 0.2)
      w = w / w.sum() if w.sum() > 1e-12 else np.full(len(w), 1 / len(w))
      total += float(by_token[s1]["score"]) * float(w @ [float(by_token[t]["score"]) for t in s2])
    vals.append(total / 2)
  assert summary["score"] == pytest.approx(np.mean(vals), rel=1e-9)
  # The groups are the units of the score's interval, keyed by their stage-1 token.
  units = split_scoring.unit_scores(tmp_path)
  assert list(units) == [g.original_token for g in split.two_stage_mapping.groups]
  np.testing.assert_allclose(list(units.values()), vals, rtol=1e-9)


def test_pre_fix_filter_and_given_ec_change_only_what_they_should(world, test_split):
  _, paths = world
  _, loader = test_split
  report = split_caches.build_metric_caches(loader, version="v2", paths=paths, progress=False)
  cache = report.load(loader.tokens[2])
  poses = scene_predictions(loader)[loader.tokens[2]]
  base = pdm_scorer.score(cache, poses)
  with_ec = pdm_scorer.score(cache, poses, two_frame_extended_comfort=np.array([0.0]))
  assert np.isnan(base["two_frame_extended_comfort"][0])
  assert with_ec["two_frame_extended_comfort"][0] == 0.0
  # EC = 0 with weight 2 of 16: score * 14 / 16.
  assert with_ec["score"][0] == pytest.approx(base["score"][0] * 14 / 16, rel=1e-12)
