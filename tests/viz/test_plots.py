"""Figures of `drivefuture_jax.viz.plots` on a tiny synthetic world (Agg).

Curves are read back from the figures and compared with the library's weight functions and an
independent numpy version of the paper's schedule; trajectories are read back from the BEV
lines; the camera projection is checked against the synthetic renderer's ray casting.
"""

import numpy as np
import pytest

from drivefuture_jax.data.features import compute_features
from drivefuture_jax.data.maps import get_map
from drivefuture_jax.diffusion.guidance import PFGSchedule, progress
from drivefuture_jax.runs import explore
from drivefuture_jax.viz import plots
from tests.figures import SETTINGS, line, render, viz_world


@pytest.fixture(scope="module")
def world(tmp_path_factory):
  return viz_world(tmp_path_factory)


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
  kin, tw = line(ax, "w_kin"), line(ax, "w_tw")
  r = kin.get_xdata()
  np.testing.assert_allclose(r, np.linspace(0, 1, 101))
  np.testing.assert_allclose(kin.get_ydata(), np.asarray(schedule.w_kin(r)), atol=1e-6)
  np.testing.assert_allclose(tw.get_ydata(), np.asarray(schedule.w_tw(r)), atol=1e-6)
  ref_kin, ref_tw = _paper_weights(
    r, schedule.w_kin_max, schedule.rho, schedule.w_tw_max, schedule.nu
  )
  np.testing.assert_allclose(kin.get_ydata(), ref_kin, atol=1e-5)
  np.testing.assert_allclose(tw.get_ydata(), ref_tw, atol=1e-5)
  steps = line(ax, "w_tw_steps")
  np.testing.assert_allclose(steps.get_xdata(), np.asarray(progress(11)))
  spans = [p for p in ax.patches if p.get_gid() == "overlap"]
  if schedule.nu < schedule.rho:
    (span,) = spans
    assert np.isclose(span.get_x(), schedule.nu)
    assert np.isclose(span.get_x() + span.get_width(), schedule.rho)
  else:
    assert spans == []
  render(fig)


def test_schedule_grid_has_one_panel_per_schedule():
  sweep = explore.schedule_sweep(None, "rho", (0.3, 0.5, 0.9))
  assert list(sweep) == ["rho=0.3", "rho=0.5", "rho=0.9"]
  assert [s.rho for s in sweep.values()] == [0.3, 0.5, 0.9]
  fig = plots.plot_guidance_schedules(sweep, ncols=2)
  visible = [ax for ax in fig.axes if ax.get_visible()]
  assert [ax.get_title() for ax in visible] == list(sweep)
  np.testing.assert_allclose(
    line(visible[2], "w_kin").get_ydata(),
    np.asarray(sweep["rho=0.9"].w_kin(np.linspace(0, 1, 201))),
    atol=1e-6,
  )
  with pytest.raises(ValueError, match="no field"):
    explore.schedule_sweep(None, "gamma", (1,))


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
  sel = line(ax, "selected")
  np.testing.assert_allclose(sel.get_xdata(), np.r_[0.0, proposals[2, :, 1]])
  np.testing.assert_allclose(sel.get_ydata(), np.r_[0.0, proposals[2, :, 0]])
  np.testing.assert_allclose(line(ax, "human").get_ydata()[1:], human[:, 0])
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
  render(fig)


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
  np.testing.assert_allclose(line(ax, "human").get_ydata()[1:], features["trajectory"][:, 0])
  np.testing.assert_allclose(line(ax, "selected").get_xdata()[1:], proposals[0, :, 1])
  explicit = plots.plot_bev_features(cached, pixel_size=1.0, show_human=False)
  (image,) = explicit.axes[0].images
  np.testing.assert_allclose(image.get_extent(), (-16.0, 16.0, 0.0, 16.0))
  assert not [line for line in explicit.axes[0].get_lines() if line.get_gid() == "human"]
  render(fig)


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
  sel = line(front, "selected")
  u, v = np.asarray(sel.get_xdata(), float), np.asarray(sel.get_ydata(), float)
  seen = np.isfinite(u)
  assert seen.sum() > 10
  w = front.images[0].get_array().shape[1]
  # Driving ahead: the path runs up the image from the bottom, around the image centre.
  assert v[seen][0] > v[seen][-1]
  assert abs(np.median(u[seen]) - w / 2) < w / 4
  render(fig)
