"""The notebook helpers of `drivefuture_jax.runs.explore` on a tiny synthetic world: scenes,
sampling under any schedule with one compiled sampler, checkpoint loading, PDM scores, settings.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.data.maps import get_map
from drivefuture_jax.diffusion import sampler as sampler_lib
from drivefuture_jax.diffusion.guidance import PFGSchedule, progress
from drivefuture_jax.diffusion.sampler import (
  SamplerConfig,
  SamplerOutput,
  SamplerTrace,
  make_sample_fn,
)
from drivefuture_jax.metrics.pdm.toy_scene import constant_velocity_poses
from drivefuture_jax.runs import build, explore
from drivefuture_jax.runs.configs import load_config
from drivefuture_jax.training.checkpointing import (
  Checkpointer,
  CheckpointError,
  save_config_json,
)
from drivefuture_jax.training.state import TrainState
from drivefuture_jax.viz import plots
from tests.conftest import ROOT, random_batch, tiny_config
from tests.figures import line, render, viz_world


@pytest.fixture(scope="module")
def world(tmp_path_factory):
  return viz_world(tmp_path_factory)


def test_guidance_settings_zero_the_right_weights():
  s = explore.guidance_settings(PFGSchedule())
  assert s["default PFG"] == PFGSchedule()
  assert (s["guidance off"].w_kin_max, s["guidance off"].w_tw_max) == (0.0, 0.0)
  assert (s["kinematic only"].w_kin_max, s["kinematic only"].w_tw_max) == (1.5, 0.0)
  assert (s["Tweedie only"].w_kin_max, s["Tweedie only"].w_tw_max) == (0.0, 2.5)


def _fake_proposals(rng, p=5, t=8):
  speed = rng.uniform(2, 8, (p, 1))
  steps = 0.5 * np.arange(1, t + 1)[None]
  x = speed * steps
  y = rng.normal(0, 0.3, (p, 1)) * steps**2
  return np.stack([x, y, np.arctan2(np.gradient(y, axis=1), np.gradient(x, axis=1))], -1)


@pytest.fixture(scope="module")
def planner():
  config = tiny_config()
  graphdef, params = nnx.split(build.build_model(config, seed=0))
  # A fresh model's future attention starts at zero; perturb it so guidance changes the output.
  rng = np.random.default_rng(3)
  leaves, tree = jax.tree.flatten(params)
  leaves = [jnp.asarray(x + 0.05 * rng.normal(size=x.shape), x.dtype) for x in leaves]
  return explore.Planner(graphdef, jax.tree.unflatten(tree, leaves), config, "test")


def test_sample_with_schedule_matches_the_sampler(planner):
  batch = random_batch(planner.config, 2, seed=4)
  batch = {"images": batch.images, "status": batch.status, "ego_motion": batch.ego_motion}
  schedule = PFGSchedule(w_kin_max=1.2, rho=0.6, w_tw_max=2.0, nu=0.2)
  out = explore.sample_with_schedule(
    planner, batch, schedule=schedule, num_proposals=3, num_steps=5, seed=1
  )
  reference = make_sample_fn(
    planner.graphdef,
    schedule=planner.diffusion,
    config=SamplerConfig(num_proposals=3, num_steps=5, guidance=schedule, trace=True),
  )(
    planner.params,
    batch["images"],
    batch["status"],
    batch["ego_motion"],
    jax.random.split(jax.random.key(1), 2),
  )
  np.testing.assert_allclose(out.proposals, reference.proposals, atol=1e-4)
  np.testing.assert_array_equal(out.selected_index, reference.selected_index)
  assert isinstance(out.trace, SamplerTrace)
  chex.assert_trees_all_close(out.trace, jax.tree.map(np.asarray, reference.trace), atol=1e-4)
  programs = sampler_lib._sample_program.cache_info()
  off = explore.sample_with_schedule(
    planner,
    batch,
    {"w_kin_max": 0.0, "w_tw_max": 0.0},
    schedule=schedule,
    num_proposals=3,
    num_steps=5,
    seed=1,
  )
  assert not np.allclose(off.proposals, out.proposals, atol=1e-3)
  np.testing.assert_array_equal(off.trace.w_kin, 0.0)
  # one compiled sampler for both schedules: the second made no new program
  assert sampler_lib._sample_program.cache_info().misses == programs.misses

  fig = plots.plot_denoising_trace(
    **explore.denoising_trace(planner, out, 0),
    steps=[0, 2, 4],
    kinematic=explore.kinematic_rollouts(batch)[0],
  )
  panels, weights = fig.axes[:3], fig.axes[3]
  np.testing.assert_allclose(line(weights, "w_kin").get_ydata(), schedule.w_kin(progress(5)))
  np.testing.assert_allclose(line(weights, "w_tw").get_ydata(), schedule.w_tw(progress(5)))
  # r = 0: kinematic only (blue); r = 0.5: both (purple); r = 1: Tweedie only (orange).
  colors = [ax.spines["top"].get_edgecolor()[:3] for ax in panels]
  expected = [plots.KIN_COLOR, plots.OVERLAP_COLOR, plots.TW_COLOR]
  from matplotlib import colors as mcolors

  np.testing.assert_allclose(colors, [mcolors.to_rgb(c) for c in expected])
  (segments,) = [c for c in panels[2].collections if c.get_gid() == "proposals"]
  assert len(segments.get_segments()) == 3
  with pytest.raises(ValueError, match="outside"):
    plots.plot_denoising_trace(**explore.denoising_trace(planner, out, 0), steps=[5])
  with pytest.raises(ValueError, match=r"\(S, P, T, 3\)"):
    plots.plot_denoising_trace(np.zeros((5, 8, 3)), out.trace.w_kin, out.trace.w_tw)
  render(fig)


def test_load_trained_model_restores_the_saved_params(tmp_path, planner):
  config = planner.config
  settings = build.train_settings(config)
  optimizer, _ = settings.make_optimizer()
  state = TrainState.create(planner.params, optimizer, seed=0, ema=settings.ema_decay > 0)
  checkpointer = Checkpointer(tmp_path)
  checkpointer.save(7, state)
  checkpointer.close()
  save_config_json(tmp_path, build.record(config))
  loaded = explore.load_trained_model(tmp_path)
  assert loaded.step == 7 and "step 7" in loaded.source
  jax.tree.map(
    lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)),
    loaded.params,
    planner.params,
  )
  with pytest.raises(CheckpointError, match="does not exist"):
    explore.load_trained_model(tmp_path / "missing", config)


def test_score_proposals_and_table(world):
  paths, loader, scenes = world
  tokens = [s.token for s in scenes]
  caches = explore.metric_caches(loader, tokens, paths=paths)
  human = np.stack([s.future_trajectory(8) for s in scenes])
  speeds = [float(np.hypot(*s.current_frame.ego_velocity)) for s in scenes]
  constant = np.stack([constant_velocity_poses(v) for v in speeds])
  stopped = np.zeros_like(human)
  proposals = np.stack([human, constant, stopped], axis=1)  # (B, 3, 8, 3)
  scores = explore.score_proposals(caches, proposals)
  assert scores["score"].shape == (2, 3)
  assert (scores["score"][:, 0] > 0.7).all()
  assert (scores["ego_progress"][:, 0] > scores["ego_progress"][:, 2]).all()
  assert (scores["score"][:, 0] > scores["score"][:, 2]).all()
  single = explore.score_proposals(caches[1:], proposals[1:])
  np.testing.assert_allclose(single["score"], scores["score"][1:])

  def output(index):
    b = proposals.shape[0]
    sel = proposals[np.arange(b), index]
    return SamplerOutput(proposals, sel, index, None, None)

  outputs = {"human picked": output(np.array([0, 0])), "stopped picked": output(np.array([2, 2]))}
  rows = explore.summarize_scores(outputs, {k: scores for k in outputs})
  assert rows[0]["selected"] == pytest.approx(scores["score"][:, 0].mean())
  assert rows[1]["EP"] == pytest.approx(scores["ego_progress"][:, 2].mean())
  assert rows[0]["best"] == pytest.approx(scores["score"].max(axis=1).mean())
  text = explore.format_table(rows)
  lines = text.splitlines()
  assert lines[0].split()[:3] == ["setting", "selected", "mean"]
  assert lines[2].startswith("human picked") and lines[3].startswith("stopped picked")
  with pytest.raises(ValueError, match="proposals must be"):
    explore.score_proposals(caches, proposals[0])

  fig = plots.plot_proposals_grid(
    explore.panels(outputs, 0, {k: scores for k in outputs}),
    scene=scenes[0],
    nuplan_map=get_map(scenes[0].metadata.map_name, paths.nuplan_maps_root),
  )
  assert [ax.get_title() for ax in fig.axes if ax.get_title()] == list(outputs)
  assert len(fig.axes) == len(outputs) + 1  # one shared colour bar
  render(fig)


def test_settings_from_environment():
  s = explore.ExploreSettings.from_env(
    {"DRIVEFUTURE_NUM_PROPOSALS": "4", "DRIVEFUTURE_WORLD": "/tmp/w", "OTHER": "1"}
  )
  assert (s.num_proposals, s.world, s.num_steps) == (4, "/tmp/w", 0)
  assert s.path("runs/demo") == explore.REPO_ROOT / "runs" / "demo"
  with pytest.raises(ValueError, match="DRIVEFUTURE_NUM_STEPS"):
    explore.ExploreSettings.from_env({"DRIVEFUTURE_NUM_STEPS": "many"})
  with pytest.raises(ValueError, match="num_scenes"):
    explore.ExploreSettings(num_scenes=0)


def test_config_takes_a_variant_as_train_py_does(tmp_path):
  spec = explore.ExploreSettings.from_env({"DRIVEFUTURE_CONFIG": "configs/demo.py:tiny"})
  assert spec.config_spec().endswith("demo.py:tiny")
  assert load_config(spec.config_spec()).to_dict() == tiny_config().to_dict()
  own = tmp_path / "mine.py"
  own.write_text((ROOT / "configs" / "demo.py").read_text())
  assert explore.ExploreSettings(config=str(own)).config_spec() == str(own)
  with pytest.raises(FileNotFoundError, match="no_such.py not found"):
    explore.ExploreSettings(config="configs/no_such.py:tiny").config_spec()
