"""The scorer end to end on the tiny world: its training run, and evaluation selecting with it."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import evaluate
from drivefuture_jax.runs import build
from drivefuture_jax.runs.cache import open_feature_cache
from drivefuture_jax.runs.configs import load_config
from drivefuture_jax.runs.evaluation import evaluate_planner
from drivefuture_jax.runs.scorer_training import (
  INFERENCE_VOCAB_FILE,
  RUN_FILE,
  VOCAB_FILE,
  check_scorer_inputs,
  load_trained_scorer,
  train_scorer_run,
)
from drivefuture_jax.runs.training import train_on
from drivefuture_jax.scorer.select import POSES_2HZ, score_proposals
from drivefuture_jax.scorer.targets import TargetStore
from drivefuture_jax.scorer.vocab import load_vocabulary
from drivefuture_jax.training.checkpointing import CheckpointError
from drivefuture_jax.training.logging import read_metrics
from tests.conftest import ROOT, tiny_config
from tests.runs.test_training import TRAIN, _data

TINY_SCORER = [
  # the planner's tiny feature sizes (configs/demo.py:tiny), so both read one feature cache
  "model.image_size=(32, 128)",
  "model.anchor_grid=(1, 4)",
  "model.bev_size=(8, 16)",
  "data.bev_pixel_size=4.0",
  "data.cache_workers=0",
  "scorer.vocab_size=12",
  "scorer.inference_vocab_size=6",
  "scorer.target_workers=1",
  "scorer.model.anchor_grid=(1, 4)",
  "scorer.model.backbone_width=8",
  "scorer.model.d_model=32",
  "scorer.model.ffn_dim=64",
  "scorer.model.num_layers=1",
  "scorer.train.batch_size=4",
  "scorer.train.epochs=2",
  "scorer.train.log_every=1",
]


def scorer_config(overrides=()):
  return load_config(ROOT / "configs" / "scorer_demo.py", [*TINY_SCORER, *overrides])


@pytest.fixture(scope="module")
def world(tiny_world):
  mp = pytest.MonkeyPatch()
  for k, v in tiny_world.items():
    mp.setenv(k, v)
  yield tiny_world
  mp.undo()


@pytest.fixture(scope="module")
def scorer_run(world, tmp_path_factory):
  workdir = tmp_path_factory.mktemp("scorer")
  result = train_scorer_run(scorer_config(), workdir, progress=False)
  return workdir, result


@pytest.fixture(scope="module")
def planner_run(world, tmp_path_factory):
  """The tiny planner trained one step (its proposals are what the scorer picks among)."""
  config = tiny_config(TRAIN)
  workdir = tmp_path_factory.mktemp("planner")
  train_on(config, workdir, _data(config), progress=False, max_steps=1)
  return workdir, config


def test_scorer_run_writes_its_parts_and_a_rerun_does_not_train(scorer_run, capsys):
  workdir, result = scorer_run
  assert result.trained and result.step > 0
  train_vocab = load_vocabulary(workdir / VOCAB_FILE)
  assert (train_vocab.size, load_vocabulary(workdir / INFERENCE_VOCAB_FILE).size) == (12, 6)
  info = json.loads((workdir / RUN_FILE).read_text())
  assert info["finished"] and info["step"] == result.step == info["total_steps"]
  assert info["total_steps"] == 2 * (info["scenes"] // 4)
  store = TargetStore(info["targets_dir"], train_vocab)
  assert len(store) >= info["scenes"]
  saved = json.loads((workdir / "config.json").read_text())
  assert saved["scorer"]["vocab_size"] == 12
  steps = [r["step"] for r in read_metrics(workdir)]
  assert steps == list(range(1, result.step + 1))
  assert (workdir / "checkpoints" / str(result.step)).is_dir()

  again = train_scorer_run(scorer_config(), workdir, progress=True)
  assert not again.trained and again.step == result.step
  assert "already finished" in capsys.readouterr().out
  # another scorer section in the same workdir is refused
  with pytest.raises(CheckpointError, match="scorer"):
    train_scorer_run(scorer_config(["scorer.train.epochs=3"]), workdir, progress=False)


def test_interrupted_run_resumes_to_the_uninterrupted_result(scorer_run, tmp_path):
  workdir, result = scorer_run
  # 2 steps (mid-epoch), then the rest: targets and vocabularies are kept, training resumes
  # from the checkpoint the first call ended with
  first = train_scorer_run(scorer_config(), tmp_path, progress=False, max_steps=2)
  assert first.step == 2
  second = train_scorer_run(scorer_config(), tmp_path, progress=False)
  assert second.trained and second.step == result.step
  assert [h["step"] for h in second.history] == list(range(3, result.step + 1))
  a, b = load_trained_scorer(workdir), load_trained_scorer(tmp_path)
  jax.tree.map(np.testing.assert_array_equal, a.params, b.params)


def test_settings_may_change_until_the_first_checkpoint(scorer_run, tmp_path, capsys):
  """A run that stopped before training (bad data, say) reruns in place with a fixed config."""
  workdir, _ = scorer_run
  shutil.copy(workdir / INFERENCE_VOCAB_FILE, tmp_path / VOCAB_FILE)  # 6 entries, not 12
  (tmp_path / "config.json").write_text(
    json.dumps(build.record(scorer_config(["scorer.vocab_size=6"])))
  )
  result = train_scorer_run(scorer_config(), tmp_path, progress=True, max_steps=1)
  assert result.step == 1 and load_vocabulary(tmp_path / VOCAB_FILE).size == 12
  assert "is not the configured one: replacing it" in capsys.readouterr().out
  assert json.loads((tmp_path / "config.json").read_text())["scorer"]["vocab_size"] == 12


@pytest.mark.slow
def test_evaluation_selects_with_the_scorer(scorer_run, planner_run, tmp_path):
  scorer_dir, _ = scorer_run
  planner_dir, config = planner_run
  out = tmp_path / "scored"
  kw = dict(workdir=planner_dir, batch_size=4, num_plots=0, progress=False)
  summary = evaluate_planner(config, "synthetic_test", out, scorer=scorer_dir, **kw)
  assert summary["scorer"]["candidates"] == "proposals" and summary["tokens"] > 0
  assert json.loads((out / "planner.json").read_text())["scorer"]["run"].endswith(
    f"step {summary['scorer']['step']}"
  )
  planned = np.load(out / "proposals.npz")
  n, p = planned["proposals"].shape[:2]
  assert planned["proposal_scores"].shape == (n, p)

  loaded = load_trained_scorer(scorer_dir)
  cache = open_feature_cache(config, "synthetic_test", progress=False)
  entries = [cache[t] for t in planned["tokens"].tolist()]
  images = jnp.asarray(np.stack([e["images"] for e in entries]))
  status = jnp.asarray(np.stack([e["status"] for e in entries]), jnp.float32)
  direct = score_proposals(
    nnx.merge(loaded.graphdef, loaded.params),
    images,
    status,
    jnp.asarray(planned["proposals"]),
    jnp.asarray(loaded.vocabulary.poses),
    weights=loaded.settings.selection,
  )
  np.testing.assert_allclose(
    planned["proposal_scores"], np.asarray(direct.proposal_scores), rtol=1e-4, atol=1e-4
  )
  best = planned["proposal_scores"].argmax(axis=1)
  np.testing.assert_array_equal(best, np.asarray(direct.proposal_index))
  np.testing.assert_array_equal(planned["selected"], planned["proposals"][np.arange(n), best])

  # the same folder with another scorer (or none) is refused
  with pytest.raises(ValueError, match="another evaluation"):
    evaluate_planner(config, "synthetic_test", out, **kw)
  other = tmp_path / "other_scorer"
  shutil.copytree(scorer_dir, other)
  with pytest.raises(ValueError, match="another evaluation"):
    evaluate_planner(config, "synthetic_test", out, scorer=other, **kw)


def test_scorer_alone_plans_with_its_vocabulary(scorer_run, planner_run, tmp_path, capsys):
  """`evaluate.py --scorer RUN` without a planner: each scene's best vocabulary entry."""
  scorer_dir, _ = scorer_run
  planner_dir, _ = planner_run
  out = tmp_path / "alone"
  args = ["--split", "synthetic_test", "--no-progress", "--num-plots", "0", "--workers", "1"]
  assert evaluate.main([*args, "--scorer", str(scorer_dir), "--output", str(out)]) == 0
  summary = json.loads((out / "summary.json").read_text())
  assert summary["scorer"]["candidates"] == "vocab" and summary["valid"] == summary["tokens"] > 0
  assert summary["planner"].startswith("scorer:")
  planned = np.load(out / "proposals.npz")
  loaded = load_trained_scorer(scorer_dir)
  vocab_2hz = np.asarray(loaded.vocabulary.poses)[:, POSES_2HZ]
  # every selected trajectory is an entry of the inference vocabulary, at 2 Hz
  dist = np.abs(planned["selected"][:, None] - vocab_2hz[None]).max(axis=(2, 3))
  assert np.all(dist.min(axis=1) < 1e-5)
  np.testing.assert_array_equal(planned["proposals"][:, 0], planned["selected"])
  capsys.readouterr()
  # the planner's choices are refused without a planner, and "vocab" with one
  with pytest.raises(SystemExit):
    evaluate.main([*args, "--scorer", str(scorer_dir), "--scorer-candidates", "proposals"])
  assert "chooses among a planner's proposals" in capsys.readouterr().err
  code = evaluate.main(
    [*args, "--scorer", str(scorer_dir), "--workdir", str(planner_dir)]
    + ["--scorer-candidates", "vocab", "--output", str(tmp_path / "x")]
  )
  assert code == 2 and "evaluate the scorer alone" in capsys.readouterr().err


def test_scorer_errors_name_the_problem(scorer_run, planner_run, tmp_path):
  scorer_dir, _ = scorer_run
  planner_dir, config = planner_run
  with pytest.raises(CheckpointError, match="not a scorer run"):
    load_trained_scorer(planner_dir)
  with pytest.raises(CheckpointError, match="does not exist"):
    load_trained_scorer(tmp_path / "nothing")
  other = tmp_path / "big_images"
  shutil.copytree(scorer_dir, other)
  saved = json.loads((other / "config.json").read_text())
  saved["model"]["image_size"] = [64, 256]
  (other / "config.json").write_text(json.dumps(saved))
  with pytest.raises(CheckpointError, match="image_size: scorer \\(64, 256\\) vs planner"):
    check_scorer_inputs(load_trained_scorer(other), config)
  with pytest.raises(CheckpointError, match="image_size"):
    evaluate_planner(
      config, "synthetic_test", tmp_path / "e", workdir=planner_dir, scorer=other, progress=False
    )


def test_evaluate_command_line_refuses_bad_scorer_arguments(planner_run, capsys):
  planner_dir, _ = planner_run
  base = ["--split", "synthetic_test", "--no-progress"]
  with pytest.raises(SystemExit):
    evaluate.main([*base, "--baseline", "human", "--scorer", str(planner_dir)])
  assert "--scorer selects among a trained planner's proposals" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    evaluate.main([*base, "--workdir", str(planner_dir), "--scorer-candidates", "proposals"])
  assert "--scorer-candidates needs --scorer" in capsys.readouterr().err
  assert evaluate.main([*base, "--workdir", str(planner_dir), "--scorer", str(planner_dir)]) == 2
  assert "is not a scorer run" in capsys.readouterr().err
