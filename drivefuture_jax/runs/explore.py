"""Helpers of the guidance-schedule notebook: a planner to sample from, scenes, settings, scores.

The notebook (notebooks/guidance_schedules.ipynb) only calls these and the plots of
`drivefuture_jax.viz.plots`:

* `ExploreSettings.from_env()`: what to load, overridable by environment variables (the test
  suite runs the notebook on a tiny generated world with few proposals and steps).
* `prepare_world`: the synthetic world (found, or generated) and the data-root variables.
* `load_planner`: the demo checkpoint when the workdir holds one (`load_trained_model`), else a
  short training run or a freshly initialised model; `Planner.source` says which.
* `sample_with_schedule`: PFG sampling under any weight schedule. The schedule enters the
  jitted sampler as per-step weight arrays (`step_weights` -> `StepWeights`), so a sweep over
  w_kin max, w_tw max, rho and nu compiles the sampler once.
* `guidance_settings`, `schedule_sweep`: named schedules (default PFG, guidance off, kinematic
  only, Tweedie only; one-parameter sweeps).
* `metric_caches`, `score_proposals`, `summarize_scores`, `format_table`: PDM scores (EPDMS by
  default) of every proposal, and a table per setting.

Shapes by name: B scenes, P proposals, T poses, S denoising steps.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import tempfile
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

from drivefuture_jax.data import maps
from drivefuture_jax.data.features import compute_features
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.splits import resolve_split
from drivefuture_jax.data.synthetic import generate
from drivefuture_jax.diffusion.guidance import PFGSchedule, step_weights
from drivefuture_jax.diffusion.sampler import (
  SamplerConfig,
  SamplerOutput,
  make_sample_fn,
  stepper_from_name,
)
from drivefuture_jax.diffusion.schedules import DDPMSchedule
from drivefuture_jax.metrics.pdm import scorer, split_caches
from drivefuture_jax.models.trajectory_tokenizer import kinematic_rollout
from drivefuture_jax.runs import build, restore
from drivefuture_jax.runs.configs import config_file, load_config, split_path_and_variant
from drivefuture_jax.runs.restore import has_checkpoint
from drivefuture_jax.runs.training import train


def _project_root() -> pathlib.Path:
  """The checkout this package runs from, or the working directory for an installed package."""
  root = pathlib.Path(__file__).resolve().parents[2]
  return root if (root / "pyproject.toml").is_file() else pathlib.Path.cwd()


REPO_ROOT = _project_root()
ENV_PREFIX = "DRIVEFUTURE_"

Array = jax.Array


# ---------------------------------------------------------------------------------------------
# Settings


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExploreSettings:
  """What the notebook loads and how much it samples.

  Each field can be set by the environment variable `DRIVEFUTURE_<FIELD>` (upper case), e.g.
  `DRIVEFUTURE_NUM_PROPOSALS=4`. Relative paths are relative to the repository root.

  Attributes:
    config: config file of a fresh or briefly trained model, optionally `file.py:variant`.
    workdir: training run whose latest checkpoint is loaded when it has one.
    world: synthetic world root (openscene/, maps/); empty: the demo's world (`runs/demo/world`,
      written by `python -m drivefuture_jax.runs.demo`) when present, else a world generated in a
      temporary folder. A named folder without a world is generated.
    split: split the scenes are picked from.
    num_scenes: B, scenes shown and scored.
    num_proposals: P per scene; 0 keeps the config's.
    num_steps: S denoising steps; 0 keeps the config's.
    train_steps: without a checkpoint, train this many steps first (0: freshly initialised).
    seed: initial-noise seed (the same for every setting, so settings differ only by guidance).
  """

  config: str = "configs/demo.py"
  workdir: str = "runs/demo/train"
  world: str = ""
  split: str = "synthetic_test"
  num_scenes: int = 4
  num_proposals: int = 0
  num_steps: int = 0
  train_steps: int = 0
  seed: int = 0

  def __post_init__(self):
    for name in ("num_scenes", "num_proposals", "num_steps", "train_steps"):
      if getattr(self, name) < 0:
        raise ValueError(f"ExploreSettings.{name} must be >= 0, got {getattr(self, name)}")
    if self.num_scenes < 1:
      raise ValueError(f"ExploreSettings.num_scenes must be >= 1, got {self.num_scenes}")

  @classmethod
  def from_env(cls, environ: Mapping[str, str] | None = None) -> ExploreSettings:
    """Defaults overridden by `DRIVEFUTURE_*` environment variables."""
    environ = os.environ if environ is None else environ
    kwargs = {}
    for field in dataclasses.fields(cls):
      raw = environ.get(ENV_PREFIX + field.name.upper())
      if raw is None:
        continue
      if field.type in ("int", int):
        try:
          kwargs[field.name] = int(raw)
        except ValueError:
          raise ValueError(
            f"{ENV_PREFIX}{field.name.upper()}={raw!r} is not an integer; unset it or pass one"
          ) from None
      else:
        kwargs[field.name] = raw
    return cls(**kwargs)

  def path(self, value: str) -> pathlib.Path:
    p = pathlib.Path(value).expanduser()
    return p if p.is_absolute() else REPO_ROOT / p

  def config_spec(self) -> str:
    """The config as `load_config` takes it: the file relative to the project root, else the
    shipped one of that name, with its `:variant` (`configs/demo.py:tiny`) when given."""
    file, variant = split_path_and_variant(self.config)
    path = self.path(str(file))
    path = path if path.is_file() else config_file(file)
    return f"{path}:{variant}" if variant else str(path)


# ---------------------------------------------------------------------------------------------
# World


def _is_world(root: pathlib.Path) -> bool:
  return (root / "openscene").is_dir() and (root / "maps").is_dir()


def prepare_world(settings: ExploreSettings, *, image_size: tuple[int, int] = (256, 144)):
  """The synthetic world to draw scenes from; sets OPENSCENE_DATA_ROOT, NUPLAN_MAPS_ROOT and
  NAVSIM_EXP_ROOT to it (training and scoring read them).

  Args:
    settings: `settings.world` names the world (see `ExploreSettings`).
    image_size: (width, height) of the camera images of a generated world.

  Returns:
    `NavsimPaths` of the world.
  """
  if settings.world:
    root = settings.path(settings.world)
  elif _is_world(REPO_ROOT / "runs" / "demo" / "world"):
    root = REPO_ROOT / "runs" / "demo" / "world"
  else:
    root = pathlib.Path(tempfile.mkdtemp(prefix="drivefuture_world_"))
  if not _is_world(root):
    print(f"generating a small synthetic world in {root}", flush=True)
    generate(
      root,
      num_logs=2,
      seed=settings.seed,
      image_size=image_size,
      frames_per_log=30,  # >= 8 training windows, one batch of configs/demo.py
      num_hard_logs=1,
      groups_per_log=1,
      pairs_per_group=1,
    )
    maps.clear_map_cache()
  paths = NavsimPaths.of_world(root)
  os.environ["OPENSCENE_DATA_ROOT"] = str(paths.openscene_data_root)
  os.environ["NUPLAN_MAPS_ROOT"] = str(paths.nuplan_maps_root)
  os.environ["NAVSIM_EXP_ROOT"] = str(paths.navsim_exp_root)
  return paths


# ---------------------------------------------------------------------------------------------
# Planner


@dataclasses.dataclass
class Planner:
  """A DriveFuture model to sample from.

  Attributes:
    graphdef: `nnx.split(model)[0]`.
    params: the model's parameters.
    config: the config it was built (and trained) with.
    source: where the parameters come from, in words.
    step: the checkpoint's training step, or None.
  """

  graphdef: Any
  params: Any
  config: ml_collections.ConfigDict
  source: str
  step: int | None = None

  @property
  def model(self):
    return nnx.merge(self.graphdef, self.params)

  @property
  def schedule(self) -> PFGSchedule:
    """The config's PFG weight schedule (the paper's defaults in configs/)."""
    return build.guidance_schedule(self.config)

  @property
  def diffusion(self) -> DDPMSchedule:
    return build.diffusion_schedule(self.config)

  @property
  def traj_mean(self) -> tuple[float, float]:
    return tuple(self.config.model.traj_mean)

  @property
  def traj_std(self) -> tuple[float, float]:
    return tuple(self.config.model.traj_std)

  def sampler(self, num_proposals: int, num_steps: int, method: str):
    """`make_sample_fn`'s `(params, images, status, ego_motion, keys, weights) -> SamplerOutput`
    with the trace: every schedule of one (P, S, method) reuses its compiled program."""
    config = SamplerConfig(
      num_proposals=num_proposals,
      num_steps=num_steps,
      stepper=stepper_from_name(method),
      trace=True,
    )
    return make_sample_fn(self.graphdef, schedule=self.diffusion, config=config)


def load_trained_model(workdir: str | os.PathLike, config=None, *, use_ema: bool = True) -> Planner:
  """The latest checkpoint of a training run, as evaluate.py loads it
  (`drivefuture_jax.runs.restore.load_trained_model`).

  Args:
    workdir: the run folder (checkpoints/, config.json).
    config: the run's config; default its saved config.json.
    use_ema: take the EMA parameters when the run kept them.

  Returns:
    The planner.

  Raises:
    CheckpointError: no run or checkpoint there, or one that does not match the config.
  """
  loaded = restore.load_trained_model(workdir, config=config, use_ema=use_ema)
  source = f"checkpoint {loaded.workdir} step {loaded.step}"
  return Planner(loaded.graphdef, loaded.params, loaded.config, source, loaded.step)


def load_planner(settings: ExploreSettings) -> Planner:
  """The demo checkpoint if `settings.workdir` holds one; otherwise a model trained here for
  `settings.train_steps` steps (in a temporary workdir), or a freshly initialised one.

  Args:
    settings: what to load.

  Returns:
    The planner; `source` says which of the three it is.
  """
  workdir = settings.path(settings.workdir)
  if has_checkpoint(workdir):
    return load_trained_model(workdir)
  config = load_config(settings.config_spec())
  if settings.train_steps > 0:
    run_dir = pathlib.Path(tempfile.mkdtemp(prefix="drivefuture_run_"))
    train(config, run_dir, progress=False, max_steps=settings.train_steps)
    planner = load_trained_model(run_dir, config)
    planner.source = (
      f"no checkpoint in {workdir}: trained {settings.config} here for {planner.step} steps "
      f"({run_dir})"
    )
    return planner
  graphdef, params = nnx.split(build.build_model(config))
  return Planner(
    graphdef,
    params,
    config,
    f"no checkpoint in {workdir}: freshly initialised {settings.config} (untrained weights)",
  )


# ---------------------------------------------------------------------------------------------
# Scenes and batches


def open_split(name: str, paths=None):
  """(Split, SceneLoader with sensors) of a split name."""
  split = resolve_split(name, paths)
  return split, split.scene_loader(paths)


def pick_scenes(loader, num_scenes: int, *, horizon: int = 8, min_speed: float = 2.0) -> list:
  """Scenes with a full human future, the ego moving, spread evenly over the split.

  Args:
    loader: a `SceneLoader` (with sensors, for the camera plots).
    num_scenes: how many.
    horizon: future poses a scene must have.
    min_speed: m/s; slower scenes are taken only when too few are faster.

  Returns:
    Up to `num_scenes` scenes.
  """
  scenes = [loader.get_scene(t) for t in loader.tokens_stage_one]
  full = [s for s in scenes if len(s.frames) - s.metadata.num_history_frames >= horizon]
  if not full:
    raise ValueError(f"no scene of the split has {horizon} future frames; use another split")
  moving = [s for s in full if np.hypot(*s.current_frame.ego_velocity) >= min_speed]
  pool = moving if len(moving) >= num_scenes else full
  idx = np.unique(np.linspace(0, len(pool) - 1, min(num_scenes, len(pool))).round().astype(int))
  return [pool[i] for i in idx]


def scene_features(scenes: Sequence[Any], config, paths=None) -> list[dict]:
  """The model's features of each scene, as the feature cache holds them (`compute_features`).

  Args:
    scenes: scenes loaded with sensors.
    config: the model's config (image, BEV and agent settings).
    paths: data roots for the maps (default: the environment).
  """
  settings = build.feature_settings(config)
  maps_root = None if paths is None else paths.nuplan_maps_root
  return [
    compute_features(s, maps.get_map(s.metadata.map_name, maps_root), settings) for s in scenes
  ]


def stack_features(features: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
  """A batch (leading axis B) of per-scene feature dicts; `token` becomes a list."""
  out = {k: np.stack([np.asarray(f[k]) for f in features]) for k in features[0] if k != "token"}
  out["token"] = [str(f.get("token", "")) for f in features]
  return out


def kinematic_rollouts(batch: Mapping[str, Any], horizon: int = 8) -> np.ndarray:
  """(B, T, 3) constant-acceleration rollouts tau^kin of a batch's `ego_motion` (B, 4)."""
  motion = jnp.asarray(batch["ego_motion"], jnp.float32)
  return np.asarray(kinematic_rollout(motion[:, :2], motion[:, 2:], horizon=horizon))


# ---------------------------------------------------------------------------------------------
# Sampling under a schedule


def sample_with_schedule(
  planner: Planner,
  batch: Mapping[str, Any],
  schedule_overrides: Mapping[str, float] | None = None,
  *,
  schedule: PFGSchedule | None = None,
  num_proposals: int | None = None,
  num_steps: int | None = None,
  method: str | None = None,
  seed: int = 0,
) -> SamplerOutput:
  """PFG sampling of a batch under a weight schedule; returns host arrays with the trace.

  Args:
    planner: the planner.
    batch: `images` (B, F, V, H, W, 3) uint8, `status` (B, 8), `ego_motion` (B, 4).
    schedule_overrides: PFGSchedule fields replacing those of `schedule`, e.g. {"w_tw_max": 0}.
    schedule: the base schedule (default: the planner config's).
    num_proposals: P (default: the config's).
    num_steps: S (default: the config's).
    method: "ddpm" or "ddim" (default: the config's).
    seed: initial-noise seed; scene b draws from `split(key(seed), B)[b]`, so equal seeds give
      equal noise under every schedule.

  Returns:
    `SamplerOutput` as numpy arrays: proposals (B, P, T, 3), selected (B, T, 3),
    selected_index (B,), actions (B, P, T, C) and trace (`SamplerTrace`: actions and x0
    (S, B, P, T, C), w_kin and w_tw (S,)).
  """
  s = planner.config.sampler
  schedule = planner.schedule if schedule is None else schedule
  if schedule_overrides:
    schedule = dataclasses.replace(schedule, **dict(schedule_overrides))
  num_proposals = s.num_proposals if num_proposals is None else num_proposals
  num_steps = s.num_steps if num_steps is None else num_steps
  method = s.method if method is None else method
  weights = step_weights(schedule, num_steps)
  run = planner.sampler(num_proposals, num_steps, method)
  b = np.asarray(batch["images"]).shape[0]
  keys = jax.random.split(jax.random.key(seed), b)
  out = run(
    planner.params,
    jnp.asarray(batch["images"]),
    jnp.asarray(batch["status"], jnp.float32),
    jnp.asarray(batch["ego_motion"], jnp.float32),
    keys,
    weights,
  )
  return jax.tree.map(np.asarray, out)


def guidance_settings(base: PFGSchedule | None = None) -> dict[str, PFGSchedule]:
  """The four settings of the notebook, from a base schedule.

  "default PFG" is the base; "guidance off" zeroes both weights (the planner conditioned on the
  null future latent alone); "kinematic only" zeroes w_tw; "Tweedie only" zeroes w_kin.
  """
  base = PFGSchedule() if base is None else base
  return {
    "default PFG": base,
    "guidance off": dataclasses.replace(base, w_kin_max=0.0, w_tw_max=0.0),
    "kinematic only": dataclasses.replace(base, w_tw_max=0.0),
    "Tweedie only": dataclasses.replace(base, w_kin_max=0.0),
  }


DEFAULT_SWEEPS = {
  "w_kin_max": (0.0, 0.75, 1.5, 3.0),
  "w_tw_max": (0.0, 1.25, 2.5, 5.0),
  "rho": (0.3, 0.5, 0.7, 0.9),
  "nu": (0.1, 0.3, 0.5, 0.7),
}
"""One-parameter sweeps around the paper's defaults (1.5, 2.5, rho 0.7, nu 0.3)."""


def schedule_sweep(
  base: PFGSchedule | None, field: str, values: Sequence[float]
) -> dict[str, PFGSchedule]:
  """`{"<field>=<value>": base with that field}` for each value."""
  base = PFGSchedule() if base is None else base
  if field not in {f.name for f in dataclasses.fields(PFGSchedule)}:
    raise ValueError(f"PFGSchedule has no field {field!r}; sweep w_kin_max, rho, w_tw_max or nu")
  return {f"{field}={v:g}": dataclasses.replace(base, **{field: float(v)}) for v in values}


def sample_settings(
  planner: Planner, batch: Mapping[str, Any], schedules: Mapping[str, PFGSchedule], **kwargs
) -> dict[str, SamplerOutput]:
  """`sample_with_schedule` for each named schedule (same noise for all); kwargs pass through."""
  return {
    name: sample_with_schedule(planner, batch, schedule=s, **kwargs)
    for name, s in schedules.items()
  }


def panels(
  outputs: Mapping[str, SamplerOutput],
  scene_index: int,
  scores: Mapping[str, Mapping[str, np.ndarray]] | None = None,
  score_column: str = "score",
) -> dict[str, dict]:
  """Per setting, one scene's proposals, selection and scores, as `plot_proposals_grid` takes."""
  out = {}
  for name, o in outputs.items():
    panel = {"proposals": o.proposals[scene_index], "selected": o.selected[scene_index]}
    if scores is not None:
      panel["scores"] = scores[name][score_column][scene_index]
    out[name] = panel
  return out


def denoising_trace(
  planner: Planner, output: SamplerOutput, scene_index: int = 0, *, source: str = "x0"
) -> dict[str, Any]:
  """One scene's trace as `plots.plot_denoising_trace` takes it (arrays only).

  Args:
    planner: the planner that sampled (its action normalisation).
    output: a sampler output with a trace (`sample_with_schedule` keeps one).
    scene_index: which of the B scenes.
    source: "x0" (Tweedie's estimates) or "sample" (the noisy samples).

  Returns:
    `trajectories` (S, P, T, 3), `w_kin` and `w_tw` (S,), `label` and `title`.
  """
  if output.trace is None:
    raise ValueError("the sampler output has no trace; sample with trace=True")
  trajs = output.trace.trajectories(planner.traj_mean, planner.traj_std, source=source)
  return {
    "trajectories": np.asarray(trajs)[:, scene_index],
    "w_kin": np.asarray(output.trace.w_kin),
    "w_tw": np.asarray(output.trace.w_tw),
    "label": "Tweedie estimates" if source == "x0" else "samples",
    "title": f"denoising trace, scene {scene_index}",
  }


# ---------------------------------------------------------------------------------------------
# PDM scores


def metric_caches(loader, tokens: Sequence[str], *, version: str = "v2", paths=None) -> list:
  """The PDM metric caches of `tokens` (built under NAVSIM_EXP_ROOT when missing).

  Raises:
    ValueError: a token's cache cannot be built (the reason is named).
  """

  report = split_caches.build_metric_caches(
    loader, version=version, paths=paths, tokens=list(tokens), progress=False
  )
  if report.failed:
    raise ValueError(f"metric caches could not be built: {report.failed}")
  return [report.load(t) for t in tokens]


def score_proposals(
  caches: Sequence[Any], proposals: np.ndarray, *, human_filter: str = "post_fix"
) -> dict[str, np.ndarray]:
  """PDM sub-scores and score of every proposal (EPDMS for v2 caches, PDMS for v1).

  Args:
    caches: B metric caches, one per scene of the batch.
    proposals: (B, P, 8, 3) local rear-axle poses.
    human_filter: v2 human filter (`ScorerConfig`).

  Returns:
    column name -> (B, P) array (NAVSIM's column names, e.g. "score", "ego_progress").
  """

  proposals = np.asarray(proposals, np.float64)
  if proposals.ndim != 4 or proposals.shape[0] != len(caches):
    raise ValueError(f"proposals must be (B={len(caches)}, P, 8, 3), got {proposals.shape}")
  config = scorer.ScorerConfig(version=caches[0].version, human_filter=human_filter)
  results = scorer.score_batch(list(caches), list(proposals), config=config)
  p = proposals.shape[1]
  columns = [k for k, v in results[0].items() if np.shape(v) == (p,)]
  return {k: np.stack([np.asarray(r[k], np.float64) for r in results]) for k in columns}


def summarize_scores(
  outputs: Mapping[str, SamplerOutput], scores: Mapping[str, Mapping[str, np.ndarray]]
) -> list[dict]:
  """One row per setting: means over the B scenes.

  Columns: `selected` score of the selected proposal; `mean` over all proposals; `best` of the
  P proposals (an oracle selection); NC, DAC and EP of the selected proposal; `spread` the mean
  distance (m) of the proposals' endpoints from their mean endpoint (diversity).
  """
  rows = []
  for name, out in outputs.items():
    sc = scores[name]
    pick = np.asarray(out.selected_index)[:, None]
    sel = {k: np.take_along_axis(v, pick, axis=1)[:, 0] for k, v in sc.items()}
    ends = np.asarray(out.proposals)[:, :, -1, :2]
    spread = np.linalg.norm(ends - ends.mean(axis=1, keepdims=True), axis=-1).mean()
    rows.append(
      {
        "setting": name,
        "selected": float(np.nanmean(sel["score"])),
        "mean": float(np.nanmean(sc["score"])),
        "best": float(np.nanmean(np.nanmax(sc["score"], axis=1))),
        "NC": float(np.nanmean(sel["no_at_fault_collisions"])),
        "DAC": float(np.nanmean(sel["drivable_area_compliance"])),
        "EP": float(np.nanmean(sel["ego_progress"])),
        "spread": float(spread),
      }
    )
  return rows


def format_table(rows: Sequence[Mapping[str, Any]]) -> str:
  """Fixed-width text table of `summarize_scores` rows (floats with 3 decimals)."""
  if not rows:
    return "(no rows)"
  columns = list(rows[0])
  cells = [[f"{r[c]:.3f}" if isinstance(r[c], float) else str(r[c]) for c in columns] for r in rows]
  widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
  line = lambda values: "  ".join(
    v.ljust(w) if i == 0 else v.rjust(w)
    for i, (v, w) in enumerate(zip(values, widths, strict=True))
  )
  return "\n".join([line(columns), line(["-" * w for w in widths]), *(line(r) for r in cells)])
