"""The mechanism diagnostics of `drivefuture_jax.runs.diagnose` on the tiny config: latent
similarities, branch differences over the steps, LatentAlign's alpha, and the CLI's files."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.diffusion.guidance import PFGSchedule, step_weights
from drivefuture_jax.metrics import perception_probe
from drivefuture_jax.runs import build, diagnose, explore, probe
from drivefuture_jax.runs.cache import open_feature_cache
from drivefuture_jax.training.checkpointing import Checkpointer, save_config_json
from drivefuture_jax.training.state import TrainState
from drivefuture_jax.training.steps import StepConfig
from tests.conftest import random_batch, tiny_config


@pytest.fixture(scope="module")
def config():
  return tiny_config()


@pytest.fixture(scope="module")
def fresh(config):
  return build.build_model(config, seed=0)


def _batch(config, n=3):
  b = random_batch(config, n, seed=2)
  return {
    "images": b.images,
    "status": b.status,
    "ego_motion": b.ego_motion,
    "trajectory": b.trajectory,
    "future_images": b.future_images,
  }


def test_latent_comparison_is_finite_and_in_range(config, fresh):
  out = nnx.jit(diagnose.latent_comparison)(fresh, _batch(config))
  for latent in diagnose.LATENTS:
    for target in ("teacher", "pooled"):
      assert f"{latent}_vs_{target}/cosine" in out
  assert "gt_vs_kin/cosine" in out and "gt_vs_null/rel_mse" in out
  for name, v in out.items():
    v = np.asarray(v)
    assert v.shape == (3,) and np.all(np.isfinite(v)), name
    if name.endswith("/cosine"):
      assert np.all(np.abs(v) <= 1 + 1e-5), name
    else:
      assert np.all(v >= 0), name


def test_a_latent_compared_with_itself_has_cosine_one(config, fresh, monkeypatch):
  """Through latent_comparison's own path: the target replaced by the compared latent."""
  monkeypatch.setattr(diagnose, "future_targets", lambda model, z_gt, fut: {"teacher": z_gt})
  out = nnx.jit(diagnose.latent_comparison)(fresh, _batch(config))
  np.testing.assert_allclose(np.asarray(out["gt_vs_teacher/cosine"]), 1.0, atol=1e-5)
  np.testing.assert_allclose(np.asarray(out["gt_vs_teacher/mse"]), 0.0, atol=1e-10)
  assert np.all(np.asarray(out["null_vs_teacher/cosine"]) < 0.999)  # others are not equal


@pytest.fixture(scope="module")
def branch_ratios(config, fresh):
  """params -> eps_branch_trace of a two-scene batch, compiled once for every parameter set."""
  b = _batch(config, 2)
  sampler_cfg = build.sampler_config(config)
  weights = step_weights(PFGSchedule(), sampler_cfg.num_steps)
  keys = jax.random.split(jax.random.key(0), 2)
  graphdef = nnx.graphdef(fresh)

  @jax.jit
  def run(params):
    m = nnx.merge(graphdef, params)
    z_t, _ = m.encode(b["images"], b["status"])
    return diagnose.eps_branch_trace(
      m,
      z_t,
      b["ego_motion"],
      keys,
      weights,
      schedule=build.diffusion_schedule(config),
      config=sampler_cfg,
    )

  return run, sampler_cfg


def test_zero_initialised_future_attention_makes_the_branches_equal(fresh, branch_ratios):
  run, cfg = branch_ratios
  out = run(nnx.state(fresh))
  s, p = cfg.num_steps, cfg.num_proposals
  for k in ("kin", "tw", "guided"):
    assert out[k].shape == (s, 2, p)
    np.testing.assert_allclose(np.asarray(out[k]), 0.0, atol=1e-6)
  assert all(r["future_out_norm"] == 0.0 for r in diagnose.future_attention_norms(fresh))
  # the check can fail: a future cross-attention that has grown separates the branches
  graphdef, params = nnx.split(fresh)
  grown = nnx.merge(graphdef, jax.tree.map(lambda x: x, params))
  rng = np.random.default_rng(0)
  for blk in grown.planner.blocks:
    kernel = blk.future_attn.out.kernel
    kernel[...] = jnp.asarray(0.3 * rng.normal(size=kernel.shape), kernel.dtype)
  out = run(nnx.state(grown))
  assert float(np.mean(out["kin"])) > 1e-3 and float(np.mean(out["tw"])) > 1e-3
  assert np.all(np.isfinite(np.asarray(out["guided"])))
  assert all(r["future_out_norm"] > 0 for r in diagnose.future_attention_norms(grown))


def test_condition_losses_are_equal_until_the_future_attention_grows(config, fresh):
  schedule = build.diffusion_schedule(config)
  graphdef = nnx.graphdef(fresh)
  batch = _batch(config, 2)

  @jax.jit
  def run(params):
    m = nnx.merge(graphdef, params)
    return diagnose.condition_losses(m, batch, jax.random.key(1), schedule=schedule, num_draws=2)

  out = {k: np.asarray(v) for k, v in run(nnx.state(fresh)).items()}
  assert set(out) == set(diagnose.CONDITIONS)
  for name, v in out.items():
    assert v.shape == (2,) and np.all(np.isfinite(v)) and np.all(v > 0), name
    np.testing.assert_allclose(v, out["none"], rtol=1e-6)
  grown = nnx.merge(graphdef, jax.tree.map(lambda x: x, nnx.state(fresh)))
  rng = np.random.default_rng(1)
  for blk in grown.planner.blocks:
    kernel = blk.future_attn.out.kernel
    kernel[...] = jnp.asarray(0.3 * rng.normal(size=kernel.shape), kernel.dtype)
  out = {k: np.asarray(v) for k, v in run(nnx.state(grown)).items()}
  assert not np.allclose(out["teacher"], out["none"], rtol=1e-3)


def test_alpha_curve_falls_from_one_to_zero():
  cfg = StepConfig(steps_per_epoch=10, total_epochs=100)
  curve = diagnose.alpha_curve(cfg, 1000, num_points=50)
  alpha = np.asarray(curve["alpha"])
  assert alpha[0] > 0.99 and alpha[-1] < 0.05 and np.all(np.diff(alpha) <= 1e-7)
  assert 0 < curve["step_alpha_below_0.5"] < curve["step_alpha_below_0.05"] <= 1000
  forced = diagnose.alpha_curve(
    StepConfig(steps_per_epoch=10, total_epochs=20, force_alpha_one=True), 200
  )
  assert set(forced["alpha"]) == {1.0} and forced["step_alpha_below_0.5"] is None


def test_summaries():
  s = diagnose.summarize(np.array([1.0, 2.0, 3.0, np.nan]))
  assert (s["mean"], s["median"], s["n"]) == (2.0, 2.0, 3)
  fams = diagnose.by_family(["a", "b", "c"], np.array([1.0, 3.0, 5.0]), {"a": "x", "b": "x"})
  assert fams == {"unlabelled": 5.0, "x": 2.0}
  assert diagnose.pick_tokens(list("abcdef"), 3) == ["a", "c", "f"]
  names = diagnose.scaled_schedules(PFGSchedule(), (0, 2))
  assert names["x0"].w_kin_max == 0 and names["x2"].w_tw_max == 2 * PFGSchedule().w_tw_max


def test_summary_and_plots_of_skewed_numbers(tmp_path):
  """A mean below the lower quartile (skewed cosines) still plots; families show their counts."""
  cos = {"mean": -0.3, "q25": -0.2, "median": -0.1, "q75": 0.0, "n": 4, "by_family": {"a": -0.3}}
  lat = {f"{n}_vs_teacher/{m}": cos for n in diagnose.LATENTS for m in ("cosine", "mse", "rel_mse")}
  result = {
    "workdir": "RUN",
    "step": 3,
    "split": "s",
    "tokens": 4,
    "model": {},
    "family_tokens": {"a": 4},
    "latents": lat,
    "eps": None,
    "alpha": {
      **diagnose.alpha_curve(StepConfig(steps_per_epoch=2, total_epochs=5), 10),
      "steps_per_epoch": 2,
      "total_steps": 10,
      "checkpoint_step": 3,
      "alpha_at_checkpoint": 0.9,
      "force_alpha_one": False,
    },
    "guidance_scales": None,
  }
  text = diagnose.markdown_summary(result)
  assert "| a (4) | -0.300 | -0.300 | -0.300 |" in text
  written = diagnose.write_plots(result, tmp_path)
  assert sorted(p.name for p in written) == ["alpha.png", "latent_similarity.png"]


def _saved_run(workdir, config, model, step):
  """A training run's folder (checkpoint, config.json, batch.json) holding `model` at `step`."""
  settings = build.train_settings(config)
  optimizer, _ = settings.make_optimizer()
  state = TrainState.create(nnx.state(model), optimizer, seed=0, ema=settings.ema_decay > 0)
  checkpointer = Checkpointer(workdir)
  checkpointer.save(step, state)
  checkpointer.close()
  save_config_json(workdir, build.record(config))
  (workdir / "batch.json").write_text(json.dumps({"steps_per_epoch": 4}))


def test_cli_writes_its_files(tiny_world, tmp_path, monkeypatch, config, fresh, capsys):
  for k, v in tiny_world.items():
    monkeypatch.setenv(k, v)
  run = tmp_path / "run"
  _saved_run(run, config, fresh, step=1)
  out = tmp_path / "diag"
  args = ["--workdir", str(run), "--split", "synthetic_test", "--out", str(out)]
  assert diagnose.main([*args, "--max-tokens", "3", "--batch-size", "2", "--scales", "0,1"]) == 0
  result = json.loads((out / "diagnostics.json").read_text())
  assert result["tokens"] == 3 and result["step"] == 1 and len(result["token_list"]) == 3
  assert -1 <= result["latents"]["gt_vs_teacher/cosine"]["mean"] <= 1
  assert len(result["eps"]["kin"]["per_step"]) == config.sampler.num_steps
  assert set(result["condition_losses"]) == set(diagnose.CONDITIONS)
  assert result["condition_losses"]["teacher"]["mean"] > 0
  # step 1 of 4 per epoch: LatentAlign's alpha(e) = 1 - sigmoid(beta (e - e0 E)) at e = 0.25
  t = config.train
  e0 = t.latent_align_e0 * t.epochs
  expected = 1.0 - 1.0 / (1.0 + np.exp(-t.latent_align_beta * (0.25 - e0)))
  assert result["alpha"]["alpha_at_checkpoint"] == pytest.approx(expected, rel=1e-4)
  assert set(result["guidance_scales"]) == {"x0", "x1"}
  for row in result["guidance_scales"].values():
    assert 0 <= row["selected"] <= 1 and row["best"] >= row["selected"] - 1e-9
  text = (out / "diagnostics.md").read_text()
  assert "## (a)" in text and "## (d)" in text
  for name in ("latent_similarity", "eps_branches", "alpha", "guidance_scales"):
    assert (out / f"{name}.png").stat().st_size > 0
  # (e) on a split of one log: every quantity is reported, none cross-validated
  pr = result["probe"]
  assert pr["logs"] == 1 and pr["tokens"] == 3
  assert set(pr["present"]) == set(pr["future"]) == set(perception_probe.TARGETS)
  assert all(row["r2"] is None and row["note"] for row in pr["present"].values())
  lines = [x for x in capsys.readouterr().out.splitlines() if x.startswith("probe:")]
  assert len(lines) == 2 * len(perception_probe.TARGETS)
  assert "## (e) Perception probe" in text
  # a folder that is no run: a clear error naming it
  assert diagnose.main(["--workdir", str(tmp_path / "none"), *args[2:]]) == 2


@pytest.fixture(scope="module")
def two_logs(tiny_world, tmp_path_factory, config, fresh):
  """The fresh tiny model saved as a run, the feature cache of synthetic_train (the tiny
  world's 2 training logs) and the ground truth of its tokens."""
  env = pytest.MonkeyPatch()
  for k, v in tiny_world.items():
    env.setenv(k, v)
  run = tmp_path_factory.mktemp("probe_run")
  _saved_run(run, config, fresh, step=1)
  paths = NavsimPaths.from_env()
  planner = explore.load_trained_model(run)
  cache = open_feature_cache(planner.config, "synthetic_train", paths=paths, progress=False)
  tokens = list(cache.tokens)
  has_future = np.array([bool(cache[t]["has_future"]) for t in tokens])
  now, later, logs = probe.ground_truth(
    explore.open_split("synthetic_train", paths)[1],
    tokens,
    has_future,
    future_offset=build.feature_settings(planner.config).future_frame_offset,
    maps_root=paths.require_maps(),
    region=perception_probe.ProbeRegion(),
  )
  yield dict(
    planner=planner, cache=cache, tokens=tokens, has_future=has_future, now=now, later=later
  )
  env.undo()


def test_probe_of_a_run_cross_validates_by_log(two_logs, config):
  t = two_logs
  pr = probe.probe_section(t["planner"], t["cache"], t["tokens"], "synthetic_train", batch_size=4)
  m = config.model
  assert pr["logs"] == 2 and pr["features"] == m.d_model * np.prod(m.bev_grid)
  assert pr["tokens"] == len(t["tokens"]) and pr["tokens_with_future"] == t["has_future"].sum()
  fitted = 0
  for frame in ("present", "future"):
    assert set(pr[frame]) == set(perception_probe.TARGETS)
    for name, row in pr[frame].items():
      if row["r2"] is None:
        assert row["note"], (frame, name)
        continue
      fitted += 1
      assert row["low"] <= row["r2"] <= row["high"] <= 1.0, (frame, name, row)
      assert row["tokens"] >= perception_probe.MIN_TOKENS and row["logs"] == 2
  assert fitted >= 4  # the lead and the adjacent car of the tiny world, in both frames
  lines = perception_probe.probe_lines({k: pr[k] for k in ("present", "future")})
  assert sum(x.startswith("probe: present lead_gap ") for x in lines) == 1
  text = "\n".join(probe.markdown_lines(pr))
  assert "| lead_gap |" in text and probe.markdown_lines(None) == ["Skipped."]


def test_probe_features_line_up_with_their_tokens(two_logs, monkeypatch):
  """Features that hold the ground truth itself predict it across the logs, in both frames;
  shuffled over the tokens they do not: features, targets and logs are paired row by row."""
  t = two_logs

  def as_features(columns):  # (N, 1, 2 per target): the value (0 where absent), its presence
    vals = np.stack([columns[k] for k in perception_probe.TARGETS], -1)
    return np.concatenate([np.nan_to_num(vals), np.isfinite(vals)], -1)[:, None]

  def section(order):
    monkeypatch.setattr(
      probe,
      "bev_tokens",
      lambda *a, **k: (as_features(t["now"])[order], as_features(t["later"]), t["has_future"]),
    )
    return probe.probe_section(t["planner"], t["cache"], t["tokens"], "synthetic_train")

  aligned = section(np.arange(len(t["tokens"])))
  assert aligned["present"]["lead_gap"]["r2"] > 0.9
  assert aligned["future"]["lead_gap"]["r2"] > 0.7
  shuffled = section(np.random.default_rng(0).permutation(len(t["tokens"])))
  for name in ("lead_gap", "adjacent_x", "adjacent_abs_y"):
    assert shuffled["present"][name]["r2"] < 0.0, name
