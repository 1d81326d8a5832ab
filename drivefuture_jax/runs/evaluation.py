"""Evaluation of a trained DriveFuture (or a baseline) on a NAVSIM split.

Pipeline: feature cache of the split's tokens -> PFG sampler over padded batches of scenes
(100 proposals each) -> one trajectory per token (medoid, design choice 7, or the trained
GTRS-Dense scorer's argmax with `scorer=RUN`, `scorer.select.score_proposals`) -> PDM score
(PDMS / EPDMS, two-stage aggregation for two-stage splits) -> outputs in one folder:

  scores.csv, summary.json    per-token sub-scores and the aggregate (metrics.pdm.split_scoring)
  proposals.npz               tokens (N,), proposals (N, P, 8, 3), selected (N, 8, 3); with a
                              scorer also proposal_scores (N, P), the selection score of every
                              proposal, and selected_proposal (N,) (-1: a vocabulary entry won)
  submission.pkl              the leaderboard file (v1 format, or v2 two-stage format)
  plots/<token>.png           BEV plots of a few scenes: map raster, agents, proposals coloured
                              by their PDM score, the selected and the human trajectory

A baseline needs no feature cache: it plans from the ego status and the human future read from
the split's logs (`scene_ego_inputs`), and its plots draw the scene from the logs and the map.

Resumable: sampled batches are kept in proposals_parts/ and scores.csv is appended row by row,
so a rerun continues where an interrupted one stopped. Each token's noise comes from its own key
(fold_in(seed, crc32(token))), so results do not depend on batching or on resuming.
"""

from __future__ import annotations

import functools
import json
import os
import pathlib
import zlib
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from drivefuture_jax import viz
from drivefuture_jax.data import features as scene_features
from drivefuture_jax.data import maps, pipeline
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.scenes import Scene, SceneLoader
from drivefuture_jax.data.splits import resolve_split
from drivefuture_jax.diffusion.sampler import make_sample_fn
from drivefuture_jax.metrics.pdm import scorer, split_caches
from drivefuture_jax.metrics.pdm.split_scoring import METRICS, score_predictions
from drivefuture_jax.metrics.submission import write_submission
from drivefuture_jax.models.trajectory_tokenizer import kinematic_rollout
from drivefuture_jax.paper import HORIZON
from drivefuture_jax.progress import progress_bar
from drivefuture_jax.runs import build
from drivefuture_jax.runs.cache import open_feature_cache
from drivefuture_jax.runs.restore import LoadedModel, load_trained_model
from drivefuture_jax.runs.scorer_training import (
  LoadedScorer,
  check_scorer_inputs,
  load_trained_scorer,
)
from drivefuture_jax.scorer.select import SelectionWeights, check_candidates, score_proposals
from drivefuture_jax.training import mesh as mesh_lib

BASELINES = ("constant_velocity", "kinematic", "human")
BASELINE_HORIZON = HORIZON
"""Poses of a baseline's trajectory: NAVSIM's 8 at 0.5 s, what the PDM score takes."""


def token_keys(tokens, seed: int) -> jax.Array:
  """One PRNG key per token, independent of batching: fold_in(key(seed), crc32(token))."""
  base = jax.random.key(seed)
  ids = np.array([zlib.crc32(str(t).encode()) & 0x7FFFFFFF for t in tokens], np.uint32)
  return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(ids))


def baseline_trajectories(
  name: str, batch: Mapping[str, np.ndarray], horizon: int = BASELINE_HORIZON
) -> np.ndarray:
  """Trajectories (B, T, 3) of a baseline planner from a batch of features or
  `scene_ego_inputs` (`ego_motion`, and for "human" `trajectory` and `has_trajectory`).

  constant_velocity: NAVSIM's ConstantVelocityAgent, the current speed straight ahead;
  kinematic: the constant-acceleration rollout tau^kin of the paper, clamped at standstill
  (`kinematic_rollout`);
  human: the logged future (where a scene has none, e.g. stage-2 scenes, constant velocity).
  """
  motion = np.asarray(batch["ego_motion"], np.float64)
  t = 0.5 * np.arange(1, horizon + 1)
  speed = np.linalg.norm(motion[:, :2], axis=-1)
  cv = np.stack(
    [speed[:, None] * t, np.zeros((len(speed), horizon)), np.zeros((len(speed), horizon))], -1
  )
  if name == "constant_velocity":
    return cv
  if name == "kinematic":
    return np.asarray(
      kinematic_rollout(jnp.asarray(motion[:, :2]), jnp.asarray(motion[:, 2:]), horizon=horizon)
    )
  if name == "human":
    has = np.asarray(batch.get("has_trajectory", np.ones(len(motion), bool)), bool)
    return np.where(has[:, None, None], np.asarray(batch["trajectory"], np.float64), cv)
  raise ValueError(f"unknown baseline {name!r}; choose from {BASELINES}")


def _parts_dir(output: pathlib.Path) -> pathlib.Path:
  return output / "proposals_parts"


def _save_part(path: pathlib.Path, **arrays) -> None:
  tmp = path.with_suffix(".tmp.npz")
  np.savez(tmp, **arrays)
  os.replace(tmp, path)


def plan_split(
  cache,
  *,
  batch_size: int,
  output: pathlib.Path,
  plan_batch,
  progress: bool = True,
) -> dict[str, np.ndarray]:
  """Runs `plan_batch(batch) -> (proposals (B, P, T, 3), selected (B, T, 3)[, extras])` over the
  cache; `extras` is a dict of more per-scene arrays (B, ...) to keep (the scorer's scores).

  Batches already in `output/proposals_parts/` are not planned again. Writes
  `output/proposals.npz` (tokens, proposals, selected, the human future `human` (N, T, 3) with
  `has_human` (N,), and the extras) and returns it as a dict.
  """
  parts = _parts_dir(output)
  parts.mkdir(parents=True, exist_ok=True)
  mesh = mesh_lib.make_mesh()
  bs = batch_size - batch_size % mesh.devices.size or mesh.devices.size
  it = pipeline.eval_iterator(
    cache,
    global_batch_size=bs,
    sharding=mesh_lib.batch_sharding(mesh),
    extra_fields=("has_trajectory",),
  )
  n_batches = -(-len(cache) // bs)
  try:
    for i, batch in enumerate(
      progress_bar(it, total=n_batches, desc="planning", disable=not progress)
    ):
      part = parts / f"part_{i:06d}.npz"
      if part.exists():
        continue
      valid = np.asarray(batch["valid"])
      proposals, selected, *extras = plan_batch(batch)
      extras = {k: np.asarray(v)[valid] for k, v in (extras[0] if extras else {}).items()}
      _save_part(
        part,
        tokens=np.asarray(batch["token"])[valid],
        proposals=np.asarray(proposals, np.float32)[valid],
        selected=np.asarray(selected, np.float32)[valid],
        human=np.asarray(batch["trajectory"], np.float32)[valid],
        has_human=np.asarray(batch["has_trajectory"])[valid],
        **extras,
      )
  finally:
    it.close()
  loaded = [np.load(p) for p in sorted(parts.glob("part_*.npz"))]
  result = {k: np.concatenate([d[k] for d in loaded]) for k in loaded[0].files}
  _save_part(output / "proposals.npz", **result)
  return result


def endpoint_spread(trajectories: np.ndarray) -> np.ndarray:
  """RMS distance (m) of the endpoints from their mean over the trajectories' axis:
  (..., N, T, 3) -> (...). Of a scene's proposals, how sure the planner is; of a split's human
  futures, how wide the data are (the convergence diagnostic compares the two)."""
  end = np.asarray(trajectories, np.float64)[..., -1, :2]
  return np.sqrt(((end - end.mean(axis=-2, keepdims=True)) ** 2).sum(-1).mean(-1))


def spread_summary(planned: Mapping[str, np.ndarray]) -> dict[str, float]:
  """`proposal_spread_m` (the mean over scenes of `endpoint_spread` of their proposals) and
  `human_spread_m` (`endpoint_spread` of the split's human futures) of `plan_split`'s output."""
  out = {}
  proposals = planned.get("proposals")
  if proposals is not None and proposals.ndim == 4 and proposals.shape[1] > 1:
    out["proposal_spread_m"] = float(endpoint_spread(proposals).mean())
  if "human" in planned and planned["has_human"].sum() > 1:
    out["human_spread_m"] = float(endpoint_spread(planned["human"][planned["has_human"]]))
  return out


def model_planner(
  loaded: LoadedModel, config, scorer: LoadedScorer | None = None, candidates: str = "proposals"
):
  """`plan_batch` for a trained model: the PFG sampler on a batch of features.

  Without a scorer the sampler's medoid is selected; with one, `scorer.select.score_proposals`
  (jitted, with the scorer run's inference vocabulary and selection weights) picks among the
  proposals ("proposals") or the proposals and the vocabulary ("proposals+vocab"), and every
  proposal's selection score is kept.
  """
  sample = make_sample_fn(
    loaded.graphdef,
    schedule=build.diffusion_schedule(loaded.config),
    config=build.sampler_config(config),
  )
  pick = None if scorer is None else scorer_selection(scorer, candidates)

  def plan_batch(batch):
    keys = token_keys(np.asarray(batch["token"]), config.seed)
    out = sample(loaded.params, batch["images"], batch["status"], batch["ego_motion"], keys)
    if pick is None:
      return out.proposals, out.selected
    scored = pick(batch["images"], batch["status"], out.proposals)
    extras = {
      "proposal_scores": scored.proposal_scores,
      "selected_proposal": scored.proposal_index,
    }
    return out.proposals, scored.trajectory, extras

  return plan_batch


def scorer_selection(scorer: LoadedScorer, candidates: str):
  """`pick(images, status, proposals) -> ProposalScores`: the scorer's jitted choice."""
  check_candidates(candidates)
  vocabulary = None if scorer.vocabulary is None else jnp.asarray(scorer.vocabulary.poses)
  run = _selection_program(scorer.graphdef, candidates, scorer.settings.selection)
  return lambda images, status, proposals: run(scorer.params, images, status, proposals, vocabulary)


@functools.lru_cache(maxsize=8)
def _selection_program(graphdef: nnx.GraphDef, candidates: str, weights: SelectionWeights):
  """The jitted `score_proposals` of a scorer structure, kept per process (as the sampler's)."""

  @jax.jit
  def run(params, images, status, proposals, vocabulary):
    model = nnx.merge(graphdef, params)
    return score_proposals(
      model, images, status, proposals, vocabulary, candidates=candidates, weights=weights
    )

  return run


def scorer_planner(scorer: LoadedScorer):
  """`plan_batch` of the scorer alone (candidates "vocab"): GTRS-Dense as a planner.

  No proposal generator: each scene's trajectory is the inference-vocabulary entry with the
  best selection score; it is also the scene's only "proposal" in proposals.npz.
  """
  if scorer.vocabulary is None:
    raise ValueError(
      f"scorer run {scorer.workdir}: no inference vocabulary to choose from "
      "(scorer.inference_vocab_size=0); the scorer alone needs one"
    )
  pick = scorer_selection(scorer, "vocab")

  def plan_batch(batch):
    images = batch["images"]
    none = jnp.zeros((images.shape[0], 0, 8, 3), jnp.float32)
    scored = pick(images, batch["status"], none)
    return scored.trajectory[:, None], scored.trajectory

  return plan_batch


def scene_ego_inputs(
  loader: SceneLoader, tokens, *, horizon: int = BASELINE_HORIZON, progress: bool = False
) -> dict[str, np.ndarray]:
  """What a baseline plans from, read from the scenes' logs (no sensor file, no feature cache).

  The same functions as the feature cache's `ego_motion`, `trajectory` and `has_trajectory`
  (`data.features.ego_motion`, `trajectory_target`), so the values are those a cache holds.

  Args:
    loader: the split's scene loader (`sensors=False` is enough).
    tokens: the tokens, in the order of the rows.
    horizon: T, poses of the human future.
    progress: show a progress bar.

  Returns:
    `token` (N,) str, `ego_motion` (N, 4) float32, `trajectory` (N, T, 3) float32 and
    `has_trajectory` (N,) bool.
  """
  tokens = [str(t) for t in tokens]
  motion = np.zeros((len(tokens), 4), np.float32)
  trajectory = np.zeros((len(tokens), horizon, 3), np.float32)
  has = np.zeros((len(tokens),), bool)
  bar = progress_bar(tokens, desc="ego status", unit="token", disable=not progress)
  for i, token in enumerate(bar):
    scene = loader.get_scene(token)
    motion[i] = scene_features.ego_motion(scene)
    trajectory[i], has[i] = scene_features.trajectory_target(scene, horizon)
  return {
    "token": np.asarray(tokens, dtype=np.str_),
    "ego_motion": motion,
    "trajectory": trajectory,
    "has_trajectory": has,
  }


def plan_baseline(
  name: str, loader: SceneLoader, *, output: pathlib.Path, progress: bool = True
) -> dict[str, np.ndarray]:
  """A baseline's trajectory for every token of the loader, planned from `scene_ego_inputs`.

  Writes `output/proposals.npz` (each scene's one trajectory is also its only proposal; the
  human future `human` with `has_human`, as `plan_split` keeps them) and returns it as a dict.
  """
  if name not in BASELINES:
    raise ValueError(f"unknown baseline {name!r}; choose from {BASELINES}")
  inputs = scene_ego_inputs(loader, loader.tokens, progress=progress)
  selected = baseline_trajectories(name, inputs).astype(np.float32)
  result = {
    "tokens": inputs["token"],
    "proposals": selected[:, None],
    "selected": selected,
    "human": inputs["trajectory"],
    "has_human": inputs["has_trajectory"],
  }
  _save_part(output / "proposals.npz", **result)
  return result


def scene_plot_features(
  scene: Scene, settings: scene_features.FeatureSettings, maps_root
) -> dict[str, np.ndarray]:
  """What `viz.plot_bev_features` draws, from a scene's logs and its map (no sensor file):
  the BEV labels, the agent boxes and the human future, computed as the feature cache does."""
  frame = scene.current_frame
  nuplan_map = maps.get_map(scene.metadata.map_name, maps_root)
  states, labels = scene_features.agent_targets(frame.annotations, settings)
  trajectory, has = scene_features.trajectory_target(scene, BASELINE_HORIZON)
  return {
    "token": np.asarray(scene.token),
    "bev_labels": scene_features.bev_semantic_map(
      nuplan_map, frame.ego_pose, frame.annotations, settings
    ),
    "agent_states": states,
    "agent_labels": labels,
    "trajectory": trajectory,
    "has_trajectory": np.bool_(has),
  }


def evaluate_planner(
  config,
  split: str,
  output: str | os.PathLike,
  *,
  workdir=None,
  checkpoint=None,
  baseline: str | None = None,
  metric: str = "epdms",
  batch_size: int = 8,
  num_plots: int = 4,
  workers: int | None = None,
  human_filter: str = "post_fix",
  traffic: str | None = None,
  progress: bool = True,
  team: Mapping[str, str] | None = None,
  scorer: str | os.PathLike | None = None,
  scorer_candidates: str | None = None,
) -> dict:
  """`evaluate.py` with a model or a baseline: plan every token of `split`, score, write outputs.

  Args:
    config: the config (for a trained run: its config, possibly with sampler overrides).
    split: split name or YAML path.
    output: output folder.
    workdir, checkpoint: the trained model (see `load_trained_model`), or
    baseline: one of BASELINES instead of a model (planned from the logs' ego status; no
      feature cache is opened or built).
    metric: "pdms" or "epdms".
    batch_size: scenes per sampler call.
    num_plots: BEV plots written to output/plots.
    workers: metric-cache processes; None: `split_caches.default_workers` of the caches to
      build (the CPUs this process may use; this process alone for a few caches).
    human_filter: the v2 human filter variant.
    traffic: "log_replay" or "reactive_idm"; None: NAVSIM's choice for the split.
    progress: progress bars.
    team: submission metadata (team_name, authors, email, institution, country).
    scorer: a scorer run (`train.py --config configs/scorer_demo.py`) that selects among the
      proposals instead of the medoid (`model_planner`); without workdir and checkpoint, the
      scorer alone plans over its inference vocabulary (`scorer_planner`).
    scorer_candidates: "proposals", "proposals+vocab" or "vocab"; default the scorer run's
      `scorer.candidates` with a model, "vocab" (the only choice) without one.

  Returns:
    The summary (also in summary.json), with "planner" and "outputs" added.
  """
  output = pathlib.Path(output)
  output.mkdir(parents=True, exist_ok=True)
  selection, scorer_run, candidates = None, None, None
  if baseline is not None:
    if baseline not in BASELINES:
      raise ValueError(f"unknown baseline {baseline!r}; choose from {BASELINES}")
    if scorer is not None:
      raise ValueError("a scorer selects among a model's proposals: pass --workdir, not --baseline")
    plan_batch, planner = None, f"baseline:{baseline}"
  elif scorer is not None and workdir is None and checkpoint is None:
    scorer_run = load_trained_scorer(scorer)
    check_scorer_inputs(scorer_run, config)
    candidates = scorer_candidates or "vocab"
    if candidates != "vocab":
      raise ValueError(
        f"scorer candidates {candidates!r} choose among a planner's proposals: give the planner "
        "(--workdir/--checkpoint), or candidates 'vocab' for the scorer alone"
      )
    plan_batch = scorer_planner(scorer_run)
    planner = f"scorer:{scorer_run.workdir.resolve()} step {scorer_run.step}"
  else:
    loaded = load_trained_model(workdir, checkpoint, config)
    if scorer is not None:
      scorer_run = load_trained_scorer(scorer)
      check_scorer_inputs(scorer_run, config)
      candidates = scorer_candidates or scorer_run.settings.candidates
      check_candidates(candidates)
      if candidates == "vocab":
        raise ValueError(
          "scorer candidates 'vocab' ignore the planner's proposals: leave out "
          "--workdir/--checkpoint to evaluate the scorer alone"
        )
      vocab = scorer_run.vocabulary
      if progress:
        print(
          f"selection: scorer {scorer_run.identity} over {candidates} "
          f"({0 if vocab is None else vocab.size} inference vocabulary entries scored along)",
          flush=True,
        )
    elif scorer_candidates is not None:
      raise ValueError("scorer_candidates needs a scorer run (--scorer)")
    plan_batch = model_planner(loaded, config, scorer_run, candidates or "proposals")
    planner = f"{loaded.workdir.resolve()} step {loaded.step}"
  if scorer_run is not None:
    selection = {"run": scorer_run.identity, "candidates": candidates}
    summary_scorer = {
      **selection,
      "workdir": str(scorer_run.workdir.resolve()),
      "step": scorer_run.step,
    }
  identity = {
    "planner": planner,
    "split": str(split),
    "sampler": config.sampler.to_dict() if baseline is None and candidates != "vocab" else None,
    "seed": int(config.seed),
  }
  if selection is not None:
    # Only with a scorer: folders of medoid evaluations keep the identity they were written with.
    identity["scorer"] = selection
  cache = None
  if baseline is not None:
    paths = NavsimPaths.from_env()
    loader = (
      resolve_split(split, paths) if isinstance(split, str | os.PathLike) else split
    ).scene_loader(paths, sensors=False)
    check_output_identity(output, identity)
    planned = plan_baseline(baseline, loader, output=output, progress=progress)
    settings, maps_root = build.feature_settings(config), paths.require_maps()

    def features_of(token):
      return scene_plot_features(loader.get_scene(token), settings, maps_root)
  else:
    cache = open_feature_cache(config, split, progress=progress)
    check_output_identity(output, identity)
    planned = plan_split(
      cache, batch_size=batch_size, output=output, plan_batch=plan_batch, progress=progress
    )
    features_of = cache.__getitem__
  predictions = dict(zip(planned["tokens"].tolist(), planned["selected"], strict=True))
  summary = score_predictions(
    split,
    predictions,
    metric=metric,
    output_dir=output,
    workers=workers,
    human_filter=human_filter,
    traffic=traffic,
    progress=progress,
  )
  summary["planner"] = planner
  summary.update(spread_summary(planned))
  if selection is not None:
    summary["scorer"] = summary_scorer
  if cache is not None:
    summary["feature_cache_skipped"] = dict(cache.skipped)
  write_submission_file(output / "submission.pkl", split, predictions, team=team)
  plots = write_plots(
    output / "plots", features_of, planned, split=split, metric=metric, num_plots=num_plots
  )
  summary["outputs"] = {
    "scores": str(output / "scores.csv"),
    "proposals": str(output / "proposals.npz"),
    "submission": str(output / "submission.pkl"),
    "plots": [str(p) for p in plots],
  }
  (output / "summary.json").write_text(json.dumps(summary, indent=2))
  return summary


def check_output_identity(output: pathlib.Path, identity: dict) -> None:
  """Refuses to resume into a folder that holds another planner's or setting's results.

  Resuming reuses the sampled batches and score rows found in `output`; they are only valid
  for the same checkpoint, split, sampler settings and seed. The identity is kept in
  `output/planner.json`.
  """
  path = output / "planner.json"
  normalised = json.loads(json.dumps(identity, sort_keys=True, default=str))
  if path.exists():
    saved = json.loads(path.read_text())
    if saved != normalised:
      diff = sorted(k for k in set(saved) | set(normalised) if saved.get(k) != normalised.get(k))
      raise ValueError(
        f"{output} holds results of another evaluation (differs in {', '.join(diff)}); pass "
        "--output with a new folder, or delete this one to start over"
      )
    return
  path.write_text(json.dumps(normalised, indent=2, sort_keys=True))


def write_submission_file(path, split, predictions, *, team=None) -> None:
  """submission.pkl: v1/v2 one-stage format, or the two-stage format for two-stage splits."""
  team = dict(
    team
    or {
      "team_name": "drivefuture_jax",
      "authors": "",
      "email": "",
      "institution": "",
      "country / region": "",
    }
  )
  resolved = resolve_split(split) if isinstance(split, str | os.PathLike) else split
  mapping = resolved.two_stage_mapping
  if mapping is None:
    write_submission(path, team=team, predictions=predictions)
    return
  stage_one = set(mapping.stage_one_tokens())
  first = {t: p for t, p in predictions.items() if t in stage_one}
  second = {t: p for t, p in predictions.items() if t not in stage_one}
  write_submission(path, team=team, first_stage_predictions=first, second_stage_predictions=second)


def write_plots(
  folder, features_of, planned, *, split, metric, num_plots: int
) -> list[pathlib.Path]:
  """BEV plots of the first `num_plots` tokens, proposals coloured by their PDM score.

  `features_of(token)` gives what `viz.plot_bev_features` draws: a feature cache's entry
  (`cache.__getitem__`), or `scene_plot_features` of the token's scene.
  """
  if num_plots <= 0:
    return []
  folder = pathlib.Path(folder)
  folder.mkdir(parents=True, exist_ok=True)
  scores = proposal_scores(split, planned, metric=metric, tokens=planned["tokens"][:num_plots])
  written = []
  for i, token in enumerate(planned["tokens"][:num_plots].tolist()):
    features = features_of(token)
    fig = viz.plot_bev_features(
      features,
      proposals=planned["proposals"][i],
      selected=planned["selected"][i],
      human=features["trajectory"] if features.get("has_trajectory", True) else None,
      scores=scores.get(token),
      title=f"{token}",
    )
    path = folder / f"{token}.png"
    fig.savefig(path, dpi=110)
    written.append(path)
  return written


def proposal_scores(split, planned, *, metric: str, tokens) -> dict[str, np.ndarray]:
  """PDM score of every proposal of the given tokens (one vectorized call per scene)."""
  version = METRICS[metric]
  paths = NavsimPaths.from_env()
  resolved = resolve_split(split, paths) if isinstance(split, str | os.PathLike) else split
  loader = resolved.scene_loader(paths, sensors=False)
  tokens = [str(t) for t in tokens]
  report = split_caches.build_metric_caches(
    loader, version=version, paths=paths, tokens=tokens, progress=False
  )
  index = {t: i for i, t in enumerate(planned["tokens"].tolist())}
  out = {}
  for t in tokens:
    if t in report.files:
      res = scorer.score(
        report.load(t),
        planned["proposals"][index[t]].astype(np.float64),
        config=scorer.ScorerConfig(version=version),
      )
      out[t] = np.asarray(res["score"])
  return out
