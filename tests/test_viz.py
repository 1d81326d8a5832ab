"""Figures and notebook helpers of `drivefuture_jax.viz` on a tiny synthetic world (Agg).

Curves are read back from the figures and compared with the library's weight functions and an
independent numpy version of the paper's schedule; trajectories are read back from the BEV
lines; the camera projection is checked against the synthetic renderer's ray casting.
"""

import io

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from matplotlib.figure import Figure

from drivefuture_jax.data.features import FeatureSettings, compute_features
from drivefuture_jax.data.maps import get_map
from drivefuture_jax.diffusion.guidance import PFGSchedule, progress
from drivefuture_jax.diffusion.sampler import (
  SamplerConfig,
  SamplerOutput,
  SamplerTrace,
  make_sample_fn,
)
from drivefuture_jax.metrics.pdm.toy_scene import constant_velocity_poses
from drivefuture_jax.runs import build, explore
from drivefuture_jax.training.checkpointing import (
  Checkpointer,
  CheckpointError,
  save_config_json,
)
from drivefuture_jax.training.state import TrainState
from drivefuture_jax.viz import plots

from .conftest import random_batch, tiny_config
from .data.conftest_features import make_world, world_paths

SETTINGS = FeatureSettings(
  image_size=(32, 128), bev_size=(16, 32), bev_pixel_size=2.0, num_agents=6, jpeg_quality=90
)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
  root = make_world(tmp_path_factory, "viz_world", seed=5)
  paths = world_paths(root)
  _, loader = explore.open_split("synthetic_test", paths)
  scenes = explore.pick_scenes(loader, 2, min_speed=1.0)
  return paths, loader, scenes


def _render(fig: Figure) -> bytes:
  buf = io.BytesIO()
  fig.savefig(buf, format="png", dpi=40)
  assert buf.getvalue()[:4] == b"\x89PNG"
  return buf.getvalue()


def _line(ax, gid):
  lines = [line for line in ax.get_lines() if line.get_gid() == gid]
  assert len(lines) == 1, (gid, [line.get_gid() for line in ax.get_lines()])
  return lines[0]


def _paper_weights(r, w_kin_max, rho, w_tw_max, nu):
  """Eqs. app_wkin and app_wtraj, written out independently of the library."""
  w_kin = np.array([w_kin_max * np.cos(np.pi * x / (2 * rho)) if x < rho else 0.0 for x in r])
  w_tw = np.array(
    [0.5 * w_tw_max * (1 - np.cos(np.pi * (x - nu) / (1 - nu))) if x > nu else 0.0 for x in r]
  )
  return w_kin, w_tw


@pytest.mark.parametrize(
  "schedule",
  [PFGSchedule(), PFGSchedule(w_kin_max=0.8, rho=0.35, w_tw_max=4.0, nu=0.6)],
  ids=["default", "no_overlap"],
)
def test_schedule_plot_curves_equal_weight_functions(schedule):
  fig = plots.plot_guidance_schedule(schedule, num_steps=11, num_points=101)
  ax = fig.axes[0]
  kin, tw = _line(ax, "w_kin"), _line(ax, "w_tw")
  r = kin.get_xdata()
  np.testing.assert_allclose(r, np.linspace(0, 1, 101))
  np.testing.assert_allclose(kin.get_ydata(), np.asarray(schedule.w_kin(r)), atol=1e-6)
  np.testing.assert_allclose(tw.get_ydata(), np.asarray(schedule.w_tw(r)), atol=1e-6)
  ref_kin, ref_tw = _paper_weights(
    r, schedule.w_kin_max, schedule.rho, schedule.w_tw_max, schedule.nu
  )
  np.testing.assert_allclose(kin.get_ydata(), ref_kin, atol=1e-5)
  np.testing.assert_allclose(tw.get_ydata(), ref_tw, atol=1e-5)
  steps = _line(ax, "w_tw_steps")
  np.testing.assert_allclose(steps.get_xdata(), np.asarray(progress(11)))
  spans = [p for p in ax.patches if p.get_gid() == "overlap"]
  if schedule.nu < schedule.rho:
    (span,) = spans
    assert np.isclose(span.get_x(), schedule.nu)
    assert np.isclose(span.get_x() + span.get_width(), schedule.rho)
  else:
    assert spans == []
  _render(fig)


def test_schedule_grid_has_one_panel_per_schedule():
  sweep = explore.schedule_sweep(None, "rho", (0.3, 0.5, 0.9))
  assert list(sweep) == ["rho=0.3", "rho=0.5", "rho=0.9"]
  assert [s.rho for s in sweep.values()] == [0.3, 0.5, 0.9]
  fig = plots.plot_guidance_schedules(sweep, ncols=2)
  visible = [ax for ax in fig.axes if ax.get_visible()]
  assert [ax.get_title() for ax in visible] == list(sweep)
  np.testing.assert_allclose(
    _line(visible[2], "w_kin").get_ydata(),
    np.asarray(sweep["rho=0.9"].w_kin(np.linspace(0, 1, 201))),
    atol=1e-6,
  )
  with pytest.raises(ValueError, match="no field"):
    explore.schedule_sweep(None, "gamma", (1,))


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


def test_bev_scene_draws_map_agents_and_trajectories(world):
  paths, _, scenes = world
  scene = scenes[0]
  rng = np.random.default_rng(0)
  proposals = _fake_proposals(rng)
  human = scene.future_trajectory(8)
  scores = np.linspace(0, 1, len(proposals))
  fig = plots.plot_bev_scene(
    scene,
    get_map(scene.metadata.map_name, paths.nuplan_maps_root),
    proposals=proposals,
    selected=proposals[2],
    scores=scores,
  )
  ax = fig.axes[0]
  gids = {c.get_gid() for c in ax.collections}
  assert {"map:lanes_polygons", "map:walkways", "ego", "proposals"} <= gids
  assert ax.xaxis_inverted() and not ax.yaxis_inverted()
  # Lines hold (y, x) and start at the rear axle.
  sel = _line(ax, "selected")
  np.testing.assert_allclose(sel.get_xdata(), np.r_[0.0, proposals[2, :, 1]])
  np.testing.assert_allclose(sel.get_ydata(), np.r_[0.0, proposals[2, :, 0]])
  np.testing.assert_allclose(_line(ax, "human").get_ydata()[1:], human[:, 0])
  (lines,) = [c for c in ax.collections if c.get_gid() == "proposals"]
  np.testing.assert_allclose(np.stack(lines.get_segments())[:, 1:], proposals[..., 1::-1])
  np.testing.assert_allclose(lines.get_array(), scores)
  assert len(fig.axes) == 2  # the score colour bar
  with pytest.raises(ValueError, match="scores"):
    plots.plot_bev_scene(
      scene,
      get_map(scene.metadata.map_name, paths.nuplan_maps_root),
      proposals=proposals,
      scores=scores[:2],
    )
  _render(fig)


def test_bev_features_from_cached_features_alone(world):
  paths, _, scenes = world
  scene = scenes[0]
  features = compute_features(
    scene, get_map(scene.metadata.map_name, paths.nuplan_maps_root), SETTINGS
  )
  proposals = _fake_proposals(np.random.default_rng(1), p=4)
  cached = {k: features[k] for k in ("bev_labels", "agent_states", "agent_labels", "trajectory")}
  # One known vehicle 12 m ahead, 3 m to the left, heading 0.3 rad, in a free row.
  free = int(np.flatnonzero(~cached["agent_labels"])[0])
  cached["agent_states"] = cached["agent_states"].copy()
  cached["agent_labels"] = cached["agent_labels"].copy()
  cached["agent_states"][free] = (12.0, 3.0, 0.3, 4.0, 2.0)
  cached["agent_labels"][free] = True
  fig = plots.plot_bev_features(cached, proposals, proposals[0], scores=np.ones(4))
  ax = fig.axes[0]
  (image,) = [i for i in ax.images if i.get_gid() == "bev_labels"]
  # Row i covers x in [2i, 2i + 2) ahead, column j covers y in [2(j - 16), 2(j - 15)).
  np.testing.assert_allclose(image.get_extent(), (-32.0, 32.0, 0.0, 32.0))
  assert image.origin == "lower" and ax.xaxis_inverted()
  np.testing.assert_array_equal(image.get_array(), features["bev_labels"])
  (agents,) = [c for c in ax.collections if c.get_gid() == "agents"]
  assert len(agents.get_paths()) == int(cached["agent_labels"].sum())
  corners = agents.get_paths()[int(cached["agent_labels"][:free].sum())].vertices[:4]
  c, s = np.cos(0.3), np.sin(0.3)
  front_left = (12.0 + 2.0 * c - 1.0 * s, 3.0 + 2.0 * s + 1.0 * c)
  assert any(np.allclose(v, front_left[::-1]) for v in corners), corners
  np.testing.assert_allclose(_line(ax, "human").get_ydata()[1:], features["trajectory"][:, 0])
  np.testing.assert_allclose(_line(ax, "selected").get_xdata()[1:], proposals[0, :, 1])
  explicit = plots.plot_bev_features(cached, pixel_size=1.0, show_human=False)
  (image,) = explicit.axes[0].images
  np.testing.assert_allclose(image.get_extent(), (-16.0, 16.0, 0.0, 16.0))
  assert not [line for line in explicit.axes[0].get_lines() if line.get_gid() == "human"]
  _render(fig)


def test_projection_inverts_the_renderers_ground_rays(world):
  _, _, scenes = world
  frame = scenes[0].current_frame
  for name in ("CAM_F0", "CAM_L0", "CAM_B0"):
    cam = frame.cameras[name]
    k, rot, t = cam.intrinsics, cam.sensor2lidar_rotation, cam.sensor2lidar_translation
    h = 2 * k[1, 2]
    pix = np.array([[10.5, 0.8 * h, 1.0], [k[0, 2], 0.95 * h, 1.0], [40.0, 0.7 * h, 1.0]])
    rays = (rot @ np.linalg.inv(k) @ pix.T).T
    ground = t + rays * (-t[2] / rays[:, 2:3])  # the renderer's ray cast to z = 0
    uv, in_front = plots.project_to_image(ground, cam)
    assert in_front.all()
    np.testing.assert_allclose(uv, pix[:, :2], atol=1e-6)
  behind = np.array([[-20.0, 0.0, 0.0]])
  assert not plots.project_to_image(behind, frame.cameras["CAM_F0"])[1].any()


def test_camera_panorama_projects_the_human_future_into_the_front_view(world):
  _, _, scenes = world
  scene = scenes[0]
  human = scene.future_trajectory(8)
  fig = plots.plot_camera_panorama(scene, selected=human, proposals=human[None] + [0, 1.0, 0])
  front = fig.axes[1]
  assert [ax.get_title() for ax in fig.axes] == ["CAM_L0", "CAM_F0", "CAM_R0"]
  sel = _line(front, "selected")
  u, v = np.asarray(sel.get_xdata(), float), np.asarray(sel.get_ydata(), float)
  seen = np.isfinite(u)
  assert seen.sum() > 10
  w = front.images[0].get_array().shape[1]
  # Driving ahead: the path runs up the image from the bottom, around the image centre.
  assert v[seen][0] > v[seen][-1]
  assert abs(np.median(u[seen]) - w / 2) < w / 4
  _render(fig)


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
  assert len(planner._samplers) == 1  # one compiled sampler for both schedules

  fig = plots.plot_denoising_trace(
    **explore.denoising_trace(planner, out, 0),
    steps=[0, 2, 4],
    kinematic=explore.kinematic_rollouts(batch)[0],
  )
  panels, weights = fig.axes[:3], fig.axes[3]
  np.testing.assert_allclose(_line(weights, "w_kin").get_ydata(), schedule.w_kin(progress(5)))
  np.testing.assert_allclose(_line(weights, "w_tw").get_ydata(), schedule.w_tw(progress(5)))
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
  _render(fig)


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
  _render(fig)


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
