"""Figures of the planner: PFG weights, BEV scenes, camera projections and the denoising trace.

Every function builds a `matplotlib.figure.Figure` itself (no pyplot state: safe under Agg,
nothing to close, nothing shown) and returns it. Functions drawing one panel also take `ax=` and
then draw into that axes and return its figure, so grids of panels share one code path with the
single plots (the notebook and evaluate.py call the same functions).

BEV convention: the ego frame (x ahead, y left, metres, rear axle at the origin) drawn with x up
and y to the left: the horizontal axis holds y and is inverted. Line data are therefore (y, x).
Trajectories are drawn from the origin through their T poses.

Artists carry gids so that tests and callers can find them: "w_kin", "w_tw", "overlap",
"proposals", "selected", "human", "ego", "agents", "bev_labels", "map:<layer>".

Shapes by name: P proposals, T poses, A agents, S denoising steps, B scenes, C action channels,
Hb x Wb BEV grid, N points.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import shapely
from matplotlib import colors as mcolors
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, PathPatch
from matplotlib.path import Path as MplPath

from drivefuture_jax import geometry
from drivefuture_jax.data.features import FRONT_CAMERAS, NUM_BEV_CLASSES
from drivefuture_jax.diffusion.guidance import PFGSchedule, progress
from drivefuture_jax.metrics.pdm.simulation import PACIFICA

KIN_COLOR = "#1f77b4"
TW_COLOR = "#ff7f0e"
OVERLAP_COLOR = "#9467bd"
HUMAN_COLOR = "#2ca02c"
SELECTED_COLOR = "#d62728"
PROPOSAL_COLOR = "#4c72b0"
EGO_COLOR = "#222222"

AGENT_COLORS = {
  "vehicle": "#3366cc",
  "pedestrian": "#dc3912",
  "bicycle": "#0099c6",
  "traffic_cone": "#ff9900",
  "barrier": "#b8a300",
  "czone_sign": "#dd4477",
  "generic_object": "#990099",
}
"""Box colour per OpenScene class; other classes are drawn grey."""

MAP_LAYERS = ("lanes_polygons", "intersections", "lane_connectors", "walkways", "crosswalks")
"""Map layers of the scene BEV, drawn in this order."""

_MAP_STYLE = {
  "lanes_polygons": dict(facecolor="#dcdcdc", edgecolor="#b0b0b0", linewidth=0.6),
  "intersections": dict(facecolor="#d0d0d0", edgecolor="#a8a8a8", linewidth=0.6),
  "lane_connectors": dict(facecolor="none", edgecolor="#9a9a9a", linewidth=0.6, linestyle="--"),
  "walkways": dict(facecolor="#e8d9b5", edgecolor="#c9b88e", linewidth=0.5),
  "crosswalks": dict(facecolor="#f7f7f7", edgecolor="#777777", linewidth=0.5, hatch="////"),
}

BEV_CLASS_NAMES = (
  "background",
  "road",
  "walkway",
  "centerline",
  "static object",
  "vehicle",
  "pedestrian",
)
"""Names of the `bev_labels` classes (`drivefuture_jax.data.features`)."""
BEV_CLASS_COLORS = ("#f3f3ee", "#d9d9d9", "#e8d9b5", "#9e9e9e", "#ff9900", "#7fa6e6", "#e67f6e")

NAVSIM_BEV_LENGTH_M = 32.0
"""Metres ahead that the BEV label map covers (NAVSIM's TransFuser; also configs/demo.py)."""


# ---------------------------------------------------------------------------------------------
# Guidance weights


def _new_axes(ax: Axes | None, figsize: tuple[float, float]) -> Axes:
  if ax is not None:
    return ax
  return Figure(figsize=figsize, layout="constrained").add_subplot()


def plot_guidance_schedule(
  schedule: PFGSchedule | None = None,
  *,
  num_steps: int | None = None,
  num_points: int = 201,
  ax: Axes | None = None,
  title: str | None = None,
) -> Figure:
  """The PFG weights w_kin(r) and w_tw(r) over denoising progress r (paper eq. pfg_schedule).

  Args:
    schedule: the weight schedule (default: the paper's 1.5, 0.7, 2.5, 0.3).
    num_steps: S; when given, the weights the sampler uses at r_i = i / (S - 1) are marked.
    num_points: points of the curves on [0, 1].
    ax: draw into this axes instead of a new figure.
    title: axes title (default: the schedule's parameters).

  Returns:
    The figure. Lines "w_kin" and "w_tw" hold (r, w(r)) exactly as the schedule computes them;
    the span "overlap" covers (nu, rho), where both sources guide.
  """
  schedule = PFGSchedule() if schedule is None else schedule
  ax = _new_axes(ax, (5.0, 3.0))
  r = np.linspace(0.0, 1.0, num_points)
  w_kin = np.asarray(schedule.w_kin(r), np.float64)
  w_tw = np.asarray(schedule.w_tw(r), np.float64)
  if schedule.nu < schedule.rho:
    ax.axvspan(
      schedule.nu, schedule.rho, color=OVERLAP_COLOR, alpha=0.12, gid="overlap", label="overlap"
    )
  (line,) = ax.plot(r, w_kin, color=KIN_COLOR, lw=2, label=r"$w_\mathrm{kin}$ (kinematic)")
  line.set_gid("w_kin")
  (line,) = ax.plot(r, w_tw, color=TW_COLOR, lw=2, label=r"$w_\mathrm{tw}$ (Tweedie)")
  line.set_gid("w_tw")
  if num_steps is not None:
    rs = np.asarray(progress(num_steps))
    ax.plot(rs, np.asarray(schedule.w_kin(rs)), ".", color=KIN_COLOR, ms=3, gid="w_kin_steps")
    ax.plot(rs, np.asarray(schedule.w_tw(rs)), ".", color=TW_COLOR, ms=3, gid="w_tw_steps")
  ax.set_xlim(0.0, 1.0)
  ax.set_ylim(bottom=0.0, top=max(schedule.w_kin_max, schedule.w_tw_max, 0.1) * 1.1)
  ax.set_xlabel("denoising progress r (0 = pure noise)")
  ax.set_ylabel("guidance weight")
  if title is None:
    title = (
      rf"$w_\mathrm{{kin}}^{{max}}$={schedule.w_kin_max:g}, $\rho$={schedule.rho:g}, "
      rf"$w_\mathrm{{tw}}^{{max}}$={schedule.w_tw_max:g}, $\nu$={schedule.nu:g}"
    )
  ax.set_title(title, fontsize=9)
  ax.legend(fontsize=7, loc="upper center")
  return ax.figure


def _grid(n: int, ncols: int, panel: tuple[float, float]) -> tuple[Figure, list[Axes]]:
  ncols = max(1, min(ncols, n))
  nrows = -(-n // ncols)
  fig = Figure(figsize=(panel[0] * ncols, panel[1] * nrows), layout="constrained")
  axes = fig.subplots(nrows, ncols, squeeze=False).ravel().tolist()
  for ax in axes[n:]:
    ax.set_visible(False)
  return fig, axes[:n]


def plot_guidance_schedules(
  schedules: Mapping[str, PFGSchedule], *, ncols: int = 4, num_steps: int | None = None
) -> Figure:
  """One `plot_guidance_schedule` panel per named schedule (e.g. a sweep of one parameter).

  Args:
    schedules: panel title -> schedule.
    ncols: panels per row.
    num_steps: S, to mark the sampler's steps.

  Returns:
    The figure, panels in the mapping's order.
  """
  fig, axes = _grid(len(schedules), ncols, (3.6, 2.6))
  for ax, (name, schedule) in zip(axes, schedules.items(), strict=True):
    plot_guidance_schedule(schedule, num_steps=num_steps, ax=ax, title=name)
  return fig


# ---------------------------------------------------------------------------------------------
# BEV drawing shared by the scene and the cached-feature plots


def _with_origin(traj: np.ndarray) -> np.ndarray:
  """(..., T, >=2) poses -> (..., T + 1, 2) xy starting at the rear axle."""
  xy = np.asarray(traj, np.float64)[..., :2]
  zero = np.zeros((*xy.shape[:-2], 1, 2))
  return np.concatenate([zero, xy], axis=-2)


def _yx(xy: np.ndarray) -> np.ndarray:
  """(..., 2) ego (x, y) -> (..., 2) plot (y, x)."""
  return np.asarray(xy)[..., ::-1]


def _draw_boxes(ax: Axes, boxes: np.ndarray, colors: Sequence[Any], gid: str, zorder: float):
  """Oriented boxes (N, 5) (x, y, heading, length, width) with a nose tick showing the heading."""
  if len(boxes) == 0:
    return
  boxes = np.asarray(boxes, np.float64)
  corners = geometry.box_corners(*boxes.T)  # (N, 4, 2)
  rings = np.concatenate([corners, corners[:, :1]], axis=1)  # closed paths end on a repeat
  patches = [PathPatch(MplPath(_yx(ring), closed=True)) for ring in rings]
  front = geometry.along_heading(boxes[:, :3], boxes[:, 3] / 2.0)  # (N, 2)
  noses = _yx(np.stack([boxes[:, :2], front], axis=1))  # (N, 2, 2) centre -> front
  collection = PatchCollection(
    patches, facecolors=colors, edgecolors="black", linewidths=0.6, alpha=0.85, zorder=zorder
  )
  collection.set_gid(gid)
  ax.add_collection(collection)
  ax.add_collection(LineCollection(noses, colors="black", linewidths=0.6, zorder=zorder + 0.1))


def _draw_ego(ax: Axes) -> None:
  v = PACIFICA
  box = np.array([[v.rear_axle_to_center, 0.0, 0.0, v.length, v.width]])
  _draw_boxes(ax, box, [EGO_COLOR], "ego", zorder=6)


def draw_trajectories(
  ax: Axes,
  *,
  proposals: np.ndarray | None = None,
  selected: np.ndarray | None = None,
  human: np.ndarray | None = None,
  kinematic: np.ndarray | None = None,
  scores: np.ndarray | None = None,
  score_label: str = "PDM score",
  score_range: tuple[float, float] = (0.0, 1.0),
  colorbar: bool = True,
) -> None:
  """Draws trajectories on a BEV axes (ego frame, see the module docstring).

  Args:
    ax: the axes.
    proposals: (P, T, >=2) proposals, thin lines; coloured by `scores` when given.
    selected: (T, >=2) the selected trajectory, thick red.
    human: (T, >=2) the human future, green.
    kinematic: (T, >=2) the kinematic rollout tau^kin, dashed.
    scores: (P,) per-proposal values for the colour map.
    score_label: colour bar label.
    score_range: colour map range.
    colorbar: add a colour bar when `scores` are given.
  """
  if proposals is not None and len(proposals):
    segments = _yx(_with_origin(proposals))
    if scores is not None:
      scores = np.asarray(scores, np.float64).reshape(-1)
      if scores.shape[0] != segments.shape[0]:
        raise ValueError(f"{segments.shape[0]} proposals but {scores.shape[0]} scores")
      lines = LineCollection(
        segments,
        array=scores,
        cmap="RdYlGn",
        norm=mcolors.Normalize(*score_range),
        linewidths=1.0,
        alpha=0.9,
        zorder=3,
      )
      if colorbar:
        ax.figure.colorbar(lines, ax=ax, label=score_label, shrink=0.7)
    else:
      lines = LineCollection(segments, colors=PROPOSAL_COLOR, linewidths=0.8, alpha=0.35, zorder=3)
    lines.set_gid("proposals")
    lines.set_label(f"proposals ({segments.shape[0]})")
    ax.add_collection(lines)
  for traj, gid, kwargs in (
    (kinematic, "kinematic", dict(color=KIN_COLOR, lw=1.5, ls="--", label=r"$\tau^\mathrm{kin}$")),
    (human, "human", dict(color=HUMAN_COLOR, lw=2.0, label="human")),
    (selected, "selected", dict(color=SELECTED_COLOR, lw=2.5, label="selected")),
  ):
    if traj is not None:
      yx = _yx(_with_origin(traj))
      ax.plot(yx[:, 0], yx[:, 1], marker="o", ms=2.5, zorder=5, gid=gid, **kwargs)


def _finish_bev(ax: Axes, limits: tuple[float, float, float, float], title: str | None) -> None:
  """limits: (x_min, x_max, y_min, y_max) in the ego frame."""
  x0, x1, y0, y1 = limits
  ax.set_xlim(y1, y0)  # y to the left
  ax.set_ylim(x0, x1)
  ax.set_aspect("equal")
  ax.set_xlabel("y (m), left +")
  ax.set_ylabel("x (m), ahead")
  if title:
    ax.set_title(title, fontsize=9)


def _trajectory_limits(*trajs, base: tuple[float, float, float, float]) -> tuple:
  """BEV limits covering `base` and the xy of all given trajectories (with a margin)."""
  x0, x1, y0, y1 = base
  pts = [np.asarray(t, np.float64)[..., :2].reshape(-1, 2) for t in trajs if t is not None]
  pts = [p[np.all(np.isfinite(p), axis=1)] for p in pts]
  pts = [p for p in pts if len(p)]
  if pts:
    allp = np.concatenate(pts)
    x0, x1 = min(x0, allp[:, 0].min() - 4), max(x1, allp[:, 0].max() + 4)
    y0, y1 = min(y0, allp[:, 1].min() - 4), max(y1, allp[:, 1].max() + 4)
  return x0, x1, y0, y1


def _legend(ax: Axes, extra: Sequence[Any] = ()) -> None:
  handles, _ = ax.get_legend_handles_labels()
  handles = [h for h in handles if not isinstance(h, LineCollection)]
  proposals = [c for c in ax.collections if c.get_gid() == "proposals"]
  if proposals:
    scored = proposals[0].get_array() is not None
    color = "#8c8c8c" if scored else PROPOSAL_COLOR
    handles.append(Line2D([], [], color=color, lw=1, label=proposals[0].get_label()))
  handles.extend(extra)
  if handles:
    ax.legend(handles=handles, fontsize=6, loc="lower left", framealpha=0.8)


# ---------------------------------------------------------------------------------------------
# BEV of a scene with its map


def _to_ego(shape: Any, ego_pose: np.ndarray) -> np.ndarray:
  """(K, 2) ego-frame points of a shapely ring or line in global coordinates."""
  return geometry.global_to_local_points(shapely.get_coordinates(shape)[:, :2], ego_pose)


def _rings_ego(shape: Any, ego_pose: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
  """Polygon rings (exteriors then holes, per polygon as one path) and lines, in the ego frame."""
  polygons, lines = [], []
  for part in shapely.get_parts(shape):
    if part.geom_type == "Polygon":
      rings = [part.exterior, *part.interiors]
      polygons.append([_to_ego(r, ego_pose) for r in rings])
    elif part.geom_type in ("LineString", "LinearRing"):
      lines.append(_to_ego(part, ego_pose))
  return polygons, lines


def draw_map(
  ax: Axes, nuplan_map: Any, ego_pose: np.ndarray, radius: float, layers=MAP_LAYERS
) -> None:
  """Draws map layers around a global pose, in that pose's ego frame.

  Args:
    ax: the axes.
    nuplan_map: a `drivefuture_jax.data.maps.NuplanMap`.
    ego_pose: (3,) global rear-axle pose (x, y, yaw).
    radius: metres around the pose (nuPlan's proximal query).
    layers: layer names; layers the map lacks are skipped.
  """
  point = (float(ego_pose[0]), float(ego_pose[1]))
  for name in layers:
    if name not in nuplan_map.layers:
      continue
    layer = nuplan_map.layers[name]
    style = _MAP_STYLE.get(name, dict(facecolor="none", edgecolor="#999999", linewidth=0.5))
    patches, lines = [], []
    for object_id in layer.ids_within(point, radius):
      polygons, polylines = _rings_ego(layer.geometries[layer.row(object_id)], ego_pose)
      for rings in polygons:
        patches.append(
          PathPatch(MplPath.make_compound_path(*[MplPath(_yx(r), closed=True) for r in rings]))
        )
      lines.extend(_yx(line) for line in polylines)
    if patches:
      collection = PatchCollection(patches, zorder=1, match_original=False, **style)
      collection.set_gid(f"map:{name}")
      ax.add_collection(collection)
    if lines:
      collection = LineCollection(
        lines,
        colors=style["edgecolor"],
        linewidths=style["linewidth"],
        linestyles=style.get("linestyle", "-"),
        zorder=1.5,
      )
      collection.set_gid(f"map:{name}")
      ax.add_collection(collection)


def plot_bev_scene(
  scene: Any,
  nuplan_map: Any,
  *,
  proposals: np.ndarray | None = None,
  selected: np.ndarray | None = None,
  human: np.ndarray | None = None,
  kinematic: np.ndarray | None = None,
  scores: np.ndarray | None = None,
  show_human: bool = True,
  radius: float = 40.0,
  colorbar: bool = True,
  ax: Axes | None = None,
  title: str | None = None,
) -> Figure:
  """BEV of a scene's current frame: map, agents by class, ego, human future and the proposals.

  Args:
    scene: a `drivefuture_jax.data.scenes.Scene`.
    nuplan_map: its map (`maps.get_map(scene.metadata.map_name)`).
    proposals: (P, T, 3) proposals in the current rear-axle frame.
    selected: (T, 3) the selected trajectory.
    human: (T, 3) the human future; by default the scene's own (when it has T future frames).
    kinematic: (T, 3) the kinematic rollout, optional.
    scores: (P,) per-proposal scores; colours the proposals (red 0 .. green 1).
    show_human: draw the human future.
    radius: metres of map around the ego.
    colorbar: add a colour bar for `scores`.
    ax: draw into this axes instead of a new figure.
    title: axes title (default: the scene token).

  Returns:
    The figure.
  """
  ax = _new_axes(ax, (6.0, 6.0))
  frame = scene.current_frame
  if show_human and human is None:
    horizon = 8 if proposals is None else np.asarray(proposals).shape[-2]
    future = len(scene.frames) - scene.metadata.num_history_frames
    if future >= horizon:
      human = scene.future_trajectory(horizon)
  half = min(radius, 30.0)
  limits = _trajectory_limits(proposals, selected, human, base=(-10.0, half + 10.0, -half, half))
  draw_map(ax, nuplan_map, frame.ego_pose, radius)
  extra = []
  annotations = frame.annotations
  if annotations is not None and len(annotations):
    boxes = annotations.boxes
    x0, x1, y0, y1 = limits
    shown = (boxes[:, 0] >= x0) & (boxes[:, 0] <= x1) & (boxes[:, 1] >= y0) & (boxes[:, 1] <= y1)
    names = [str(n) for n in annotations.names[shown]]
    states = boxes[shown][:, [0, 1, 6, 3, 4]]
    _draw_boxes(ax, states, [AGENT_COLORS.get(n, "#888888") for n in names], "agents", zorder=4)
    for name in sorted(set(names)):
      extra.append(Patch(color=AGENT_COLORS.get(name, "#888888"), label=name))
  _draw_ego(ax)
  draw_trajectories(
    ax,
    proposals=proposals,
    selected=selected,
    human=human if show_human else None,
    kinematic=kinematic,
    scores=scores,
    colorbar=colorbar,
  )
  _finish_bev(ax, limits, scene.token if title is None else title)
  _legend(ax, extra)
  return ax.figure


# ---------------------------------------------------------------------------------------------
# BEV from cached features


def plot_bev_features(
  features: Mapping[str, Any],
  proposals: np.ndarray | None = None,
  selected: np.ndarray | None = None,
  human: np.ndarray | None = None,
  scores: np.ndarray | None = None,
  *,
  kinematic: np.ndarray | None = None,
  pixel_size: float | None = None,
  show_human: bool = True,
  colorbar: bool = True,
  ax: Axes | None = None,
  title: str | None = None,
) -> Figure:
  """BEV from one token's cached features alone: label raster, vehicles, ego and trajectories.

  Args:
    features: a `FeatureCache` entry (or `compute_features` output): `bev_labels` (Hb, Wb),
      `agent_states` (A, 5), `agent_labels` (A,), optionally `trajectory` (T, 3),
      `has_trajectory` and `token`.
    proposals: (P, T, 3) proposals.
    selected: (T, 3) the selected trajectory.
    human: (T, 3) human future; by default the features' `trajectory` (when `has_trajectory`).
    scores: (P,) per-proposal scores; colours the proposals.
    kinematic: (T, 3) the kinematic rollout, optional.
    pixel_size: metres per BEV cell; default 32 m / Hb, the extent NAVSIM and our configs use
      (pass `FeatureCache.settings.bev_pixel_size` to be exact).
    show_human: draw the human future.
    colorbar: add a colour bar for `scores`.
    ax: draw into this axes instead of a new figure.
    title: axes title (default: the token when the features hold one).

  Returns:
    The figure.
  """
  ax = _new_axes(ax, (6.0, 4.5))
  labels = np.asarray(features["bev_labels"])
  hb, wb = labels.shape
  p = NAVSIM_BEV_LENGTH_M / hb if pixel_size is None else float(pixel_size)
  cmap = mcolors.ListedColormap(BEV_CLASS_COLORS)
  norm = mcolors.BoundaryNorm(np.arange(NUM_BEV_CLASSES + 1) - 0.5, NUM_BEV_CLASSES)
  image = ax.imshow(
    labels,
    origin="lower",
    extent=(-wb / 2 * p, wb / 2 * p, 0.0, hb * p),
    cmap=cmap,
    norm=norm,
    interpolation="nearest",
    zorder=0,
  )
  image.set_gid("bev_labels")
  present = sorted(set(np.unique(labels).tolist()) - {0})
  extra = [Patch(color=BEV_CLASS_COLORS[c], label=BEV_CLASS_NAMES[c]) for c in present]
  states = np.asarray(features.get("agent_states", np.zeros((0, 5))))
  mask = np.asarray(features.get("agent_labels", np.ones(len(states), bool)), bool)
  _draw_boxes(ax, states[mask], [AGENT_COLORS["vehicle"]] * int(mask.sum()), "agents", zorder=4)
  _draw_ego(ax)
  if show_human and human is None and "trajectory" in features:
    if bool(np.asarray(features.get("has_trajectory", True))):
      human = np.asarray(features["trajectory"])
  draw_trajectories(
    ax,
    proposals=proposals,
    selected=selected,
    human=human if show_human else None,
    kinematic=kinematic,
    scores=scores,
    colorbar=colorbar,
  )
  limits = _trajectory_limits(
    proposals, selected, human, base=(-8.0, hb * p, -wb / 2 * p, wb / 2 * p)
  )
  if title is None and "token" in features:
    title = str(features["token"])
  _finish_bev(ax, limits, title)
  _legend(ax, extra)
  return ax.figure


def plot_proposals_grid(
  panels: Mapping[str, Mapping[str, Any]],
  *,
  scene: Any = None,
  nuplan_map: Any = None,
  features: Mapping[str, Any] | None = None,
  ncols: int = 4,
  radius: float = 35.0,
) -> Figure:
  """One BEV panel per named result, over the same scene (e.g. guidance settings side by side).

  Args:
    panels: title -> dict with any of `proposals` (P, T, 3), `selected` (T, 3), `scores` (P,),
      `kinematic` (T, 3).
    scene, nuplan_map: draw over the scene's map (`plot_bev_scene`); else
    features: draw over cached features (`plot_bev_features`).
    ncols: panels per row.
    radius: map radius for scene panels.

  Returns:
    The figure.
  """
  if scene is None and features is None:
    raise ValueError("pass scene and nuplan_map, or features, as the background of the panels")
  fig, axes = _grid(len(panels), ncols, (3.8, 4.2))
  for i, (ax, (name, panel)) in enumerate(zip(axes, panels.items(), strict=True)):
    kwargs = {k: panel.get(k) for k in ("proposals", "selected", "scores", "kinematic")}
    kwargs["colorbar"] = i == len(axes) - 1  # one colour bar (all panels share the 0..1 range)
    if scene is not None:
      plot_bev_scene(scene, nuplan_map, ax=ax, title=name, radius=radius, **kwargs)
    else:
      plot_bev_features(features, ax=ax, title=name, **kwargs)
    if ax.get_legend() is not None and ax is not axes[0]:
      ax.get_legend().remove()
  return fig


# ---------------------------------------------------------------------------------------------
# Cameras


def project_to_image(points: np.ndarray, camera: Any, *, near: float = 0.5):
  """Pinhole projection of ego-frame points into one camera (lens distortion ignored).

  The calibration is OpenScene's: `sensor2lidar_rotation` R and `sensor2lidar_translation` t map
  camera coordinates (x right, y down, z forward) to the LiDAR frame, p = R p_cam + t. The LiDAR
  frame is taken to be the ego frame: exact for the synthetic world; for OpenScene logs it drops
  the LiDAR's fixed mounting offset, which LogFrame does not keep.

  Args:
    points: (N, 3) points in the ego (LiDAR) frame.
    camera: a `drivefuture_jax.data.logs.CameraInfo`.
    near: points closer than this in front of the camera are marked not visible.

  Returns:
    (uv (N, 2) pixel coordinates, in_front (N,) bool).
  """
  rotation = np.asarray(camera.sensor2lidar_rotation, np.float64)
  translation = np.asarray(camera.sensor2lidar_translation, np.float64)
  intrinsics = np.asarray(camera.intrinsics, np.float64)
  p_cam = (np.asarray(points, np.float64) - translation) @ rotation
  in_front = p_cam[:, 2] > near
  uvw = p_cam @ intrinsics.T
  uv = uvw[:, :2] / np.where(in_front, uvw[:, 2], 1.0)[:, None]
  return uv, in_front


def _dense_ground_path(traj: np.ndarray, ground_z: float, per_segment: int) -> np.ndarray:
  """(T, >=2) poses -> (N, 3) points along the path from the rear axle, on the ground plane."""
  xy = _with_origin(traj)
  s = np.linspace(0.0, 1.0, per_segment, endpoint=False)
  pts = (xy[:-1, None] * (1 - s)[:, None] + xy[1:, None] * s[:, None]).reshape(-1, 2)
  pts = np.concatenate([pts, xy[-1:]])
  return np.concatenate([pts, np.full((len(pts), 1), ground_z)], axis=1)


def plot_camera_panorama(
  scene: Any,
  *,
  selected: np.ndarray | None = None,
  proposals: np.ndarray | None = None,
  human: np.ndarray | None = None,
  cameras: Sequence[str] = FRONT_CAMERAS,
  frame_index: int | None = None,
  ground_z: float = 0.0,
  points_per_segment: int = 12,
  title: str | None = None,
) -> Figure:
  """The front cameras side by side with trajectories projected onto the ground.

  Trajectories are lifted to the ground plane z = `ground_z` of the ego frame, densified along
  their segments and projected with each camera's pinhole model (`project_to_image`: the LiDAR
  frame of the calibration is taken as the ego frame; lens distortion is ignored). Parts behind a
  camera or outside its image are not drawn.

  Args:
    scene: a `Scene` loaded with sensors.
    selected: (T, 3) the selected trajectory (thick red).
    proposals: (P, T, 3) proposals (thin).
    human: (T, 3) the human future (green).
    cameras: camera names, left to right.
    frame_index: frame whose images and calibration are used (default: the current frame).
    ground_z: ground height in the ego frame (0 for the synthetic world, whose calibration frame
      is the ego frame on the ground; for OpenScene logs, minus the LiDAR's mounting height).
    points_per_segment: points per trajectory segment for the projection.
    title: figure title (default: the scene token).

  Returns:
    The figure, one axes per camera; projected lines have gids "selected", "human", "proposals".
  """
  frame_index = scene.metadata.num_history_frames - 1 if frame_index is None else frame_index
  frame = scene.frames[frame_index]
  images = [scene.load_image(frame_index, name) for name in cameras]
  h, w = images[0].shape[:2]
  fig = Figure(figsize=(3.2 * len(cameras), 3.2 * h / w + 0.5), layout="constrained")
  axes = fig.subplots(1, len(cameras), squeeze=False)[0]
  lines = []
  if proposals is not None:
    for traj in np.asarray(proposals):
      lines.append((traj, "proposals", dict(color=PROPOSAL_COLOR, lw=0.7, alpha=0.4)))
  if human is not None:
    lines.append((human, "human", dict(color=HUMAN_COLOR, lw=2.0)))
  if selected is not None:
    lines.append((selected, "selected", dict(color=SELECTED_COLOR, lw=2.5)))
  for ax, name, image in zip(axes, cameras, images, strict=True):
    ax.imshow(image)
    ih, iw = image.shape[:2]
    for traj, gid, style in lines:
      pts = _dense_ground_path(np.asarray(traj), ground_z, points_per_segment)
      uv, visible = project_to_image(pts, frame.cameras[name])
      inside = visible & (uv[:, 0] >= 0) & (uv[:, 0] <= iw) & (uv[:, 1] >= 0) & (uv[:, 1] <= ih)
      if inside.any():
        uv = np.where(inside[:, None], uv, np.nan)
        ax.plot(uv[:, 0], uv[:, 1], gid=gid, **style)
    ax.set_xlim(0, iw)
    ax.set_ylim(ih, 0)
    ax.set_title(name, fontsize=8)
    ax.set_axis_off()
  fig.suptitle(scene.token if title is None else title, fontsize=9)
  return fig


# ---------------------------------------------------------------------------------------------
# Denoising trace


def default_trace_steps(num_steps: int, num_panels: int = 6) -> list[int]:
  """Evenly spaced loop indices 0 .. S - 1 (first and last included), at most `num_panels`."""
  return sorted({int(round(i)) for i in np.linspace(0, num_steps - 1, num_panels)})


def _dominant_source(w_kin: float, w_tw: float) -> tuple[str, str]:
  if w_kin <= 0 and w_tw <= 0:
    return "unguided", "#888888"
  if w_kin > 0 and w_tw > 0:
    return ("both, kinematic ahead" if w_kin >= w_tw else "both, Tweedie ahead"), OVERLAP_COLOR
  return ("kinematic", KIN_COLOR) if w_kin > 0 else ("Tweedie", TW_COLOR)


def plot_denoising_trace(
  trajectories: np.ndarray,
  w_kin: np.ndarray,
  w_tw: np.ndarray,
  *,
  steps: Sequence[int] | None = None,
  label: str = "Tweedie estimates",
  kinematic: np.ndarray | None = None,
  human: np.ndarray | None = None,
  num_panels: int = 6,
  title: str = "denoising trace",
) -> Figure:
  """Proposals at chosen denoising steps, with the weights of the two guidance sources.

  Top row: one BEV panel per chosen step with that step's proposals of one scene, framed in the
  colour of the guiding source (blue kinematic, orange Tweedie, purple both, grey none) and titled
  with r, w_kin and w_tw. Bottom row: w_kin and w_tw per step, chosen steps marked, so the
  hand-over from the kinematic to the Tweedie source reads across the panels.

  Args:
    trajectories: (S, P, T, 3) one scene's proposals (x, y, heading) after every step i (0 the
      noisiest): `SamplerTrace.trajectories(...)[:, b]`, Tweedie's x0 or the noisy samples.
    w_kin, w_tw: (S,) the guidance weights applied at each step (`SamplerTrace.w_kin/w_tw`).
    steps: loop indices to show (default `default_trace_steps(S, num_panels)`).
    label: what the trajectories are, for the title.
    kinematic: (T, 3) the kinematic rollout tau^kin, dashed in every panel.
    human: (T, 3) the human future, in every panel.
    num_panels: panels when `steps` is not given.
    title: the figure's title, before the label.

  Returns:
    The figure; panel axes first, the weight axes last.
  """
  trajectories = np.asarray(trajectories, np.float64)
  w_kin, w_tw = np.asarray(w_kin, np.float64), np.asarray(w_tw, np.float64)
  num_steps = w_kin.shape[0]
  if trajectories.ndim != 4 or trajectories.shape[0] != num_steps or w_tw.shape != w_kin.shape:
    raise ValueError(
      f"trajectories must be (S, P, T, 3) with S = {num_steps} weights per source, got "
      f"{trajectories.shape}, w_kin {w_kin.shape}, w_tw {w_tw.shape}"
    )
  steps = default_trace_steps(num_steps, num_panels) if steps is None else list(steps)
  for s in steps:
    if not 0 <= s < num_steps:
      raise ValueError(f"step {s} is outside the trace's {num_steps} steps")
  trajs = trajectories[np.asarray(steps)]
  final = trajectories[-1]
  limits = _trajectory_limits(final, kinematic, human, base=(-6.0, 10.0, -8.0, 8.0))
  n = len(steps)
  fig = Figure(figsize=(2.8 * n, 6.6), layout="constrained")
  grid = fig.add_gridspec(2, n, height_ratios=(3.0, 1.2))
  rs = np.asarray(progress(num_steps))
  for k, s in enumerate(steps):
    ax = fig.add_subplot(grid[0, k])
    _draw_ego(ax)
    draw_trajectories(ax, proposals=trajs[k], kinematic=kinematic, human=human)
    name, color = _dominant_source(w_kin[s], w_tw[s])
    for spine in ax.spines.values():
      spine.set_edgecolor(color)
      spine.set_linewidth(2.5)
    _finish_bev(
      ax,
      limits,
      f"step {s}, r={rs[s]:.2f}\n{name}\n"
      rf"$w_\mathrm{{kin}}$={w_kin[s]:.2f}  $w_\mathrm{{tw}}$={w_tw[s]:.2f}",
    )
    if k:
      ax.set_ylabel("")
  wax = fig.add_subplot(grid[1, :])
  (line,) = wax.plot(np.arange(num_steps), w_kin, color=KIN_COLOR, lw=2, label=r"$w_\mathrm{kin}$")
  line.set_gid("w_kin")
  (line,) = wax.plot(np.arange(num_steps), w_tw, color=TW_COLOR, lw=2, label=r"$w_\mathrm{tw}$")
  line.set_gid("w_tw")
  for s in steps:
    wax.axvline(s, color="black", lw=0.8, ls=":")
  wax.set_xlim(0, max(num_steps - 1, 1))
  wax.set_xlabel("sampler step i (0 = noisiest)")
  wax.set_ylabel("weight")
  wax.legend(fontsize=7, loc="upper center")
  fig.suptitle(f"{title} ({label})", fontsize=10)
  return fig
