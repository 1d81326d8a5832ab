"""Selection with the learned scorer: proposals to 10 Hz, the GTRS score, the argmax.

GTRS scores trajectories of 40 poses at 10 Hz. The planner's proposals are 8 poses at 2 Hz, so
they are first resampled as GTRS resamples them (`predict_step_combined`: the proposal, with the
ego pose at t = 0 prepended, becomes nuPlan's `InterpolatedTrajectory`, sampled every 0.1 s over
4 s, the t = 0 state dropped): x and y linear in time, the heading unwrapped, linear, wrapped
again. The 2 Hz poses are then samples 4, 9, ..., 39 (`POSES_2HZ`).

The selection score of a candidate (GTRS's `eval_dp_proposals`) is

  0.01 log softmax(imi) + 0.1 log sig(TL) + 0.5 log sig(NC) + 0.5 log sig(DAC)
  + 0.5 log sig(DDC) + 3 log(5 sig(TTC) + 5 sig(EP) + 2 sig(LK)),

the softmax taken over every scored candidate. GTRS scores the vocabulary and the proposals
together (one self-attention over all of them) and takes the argmax over both
("proposals+vocab"); the paper's algorithm takes it over the proposals only ("proposals"). The
candidate axis is laid out [V vocabulary entries, P proposals] in both cases. "vocab" is the
scorer alone as a planner (GTRS-Dense without a proposal generator): the argmax over the
vocabulary, with no proposals (P = 0).

Everything here is jit-compatible; `candidates` and `num_vocab` are static.

Shapes by name: B scenes, P proposals, V vocabulary entries, K = V + P candidates.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Literal

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from drivefuture_jax.geometry import principal_value
from drivefuture_jax.scorer import IMITATION, METRICS

Array = jax.Array
Candidates = Literal["proposals", "proposals+vocab", "vocab"]
CANDIDATES = ("proposals", "proposals+vocab", "vocab")

STEPS_PER_POSE = 5
"""10 Hz samples per 2 Hz pose interval (0.5 s / 0.1 s)."""
POSES_2HZ = np.arange(STEPS_PER_POSE - 1, 40, STEPS_PER_POSE)
"""Indices of the 2 Hz poses (t = 0.5, 1.0, ..., 4.0 s) among 40 poses at 10 Hz: 4, 9, ..., 39."""


def _interpolation_table(num_poses: int) -> tuple[np.ndarray, np.ndarray]:
  """(lo, frac) of each 10 Hz sample j = 1 .. 5 num_poses between knots lo and lo + 1."""
  t = np.arange(1, STEPS_PER_POSE * num_poses + 1) / STEPS_PER_POSE
  lo = np.minimum(np.floor(t + 1e-9).astype(np.int32), num_poses - 1)
  return lo, t - lo


def interpolate_to_10hz(poses: Array) -> Array:
  """Resamples 2 Hz trajectories to 10 Hz as GTRS does (see the module docstring).

  Args:
    poses: (..., T2, 3) local (x, y, heading) at 0.5 s, 1.0 s, ...; the ego at t = 0 is the
      origin of the frame.

  Returns:
    (..., 5 T2, 3) poses at 0.1 s, ..., 0.5 T2 s (40 for T2 = 8); every fifth is an input pose.
    numpy for numpy input (in its dtype), else a jax array.
  """
  # numpy in, numpy out (float64 on the host: vocabularies, targets); jax arrays stay in jax.
  xp = np if isinstance(poses, np.ndarray) else jnp
  poses = xp.asarray(poses)
  lo, frac = _interpolation_table(poses.shape[-2])
  full = xp.concatenate([xp.zeros_like(poses[..., :1, :]), poses], axis=-2)
  heading = xp.unwrap(full[..., 2], axis=-1)
  full = xp.concatenate([full[..., :2], heading[..., None]], axis=-1)
  a, b = full[..., lo, :], full[..., lo + 1, :]
  out = a + (b - a) * frac[:, None].astype(full.dtype)
  return xp.concatenate([out[..., :2], principal_value(out[..., 2:])], axis=-1)


def to_2hz(poses_10hz: Array) -> Array:
  """(..., 40, 3) poses at 10 Hz -> (..., 8, 3) at 2 Hz (samples `POSES_2HZ`)."""
  return poses_10hz[..., POSES_2HZ, :]


@dataclasses.dataclass(frozen=True, kw_only=True)
class SelectionWeights:
  """Weights of the selection score (GTRS-Dense's inference over DP proposals).

  Attributes:
    imitation: weight of log softmax(imi).
    traffic_light, collision, drivable_area, driving_direction: weights of log sig(TL), log
      sig(NC), log sig(DAC), log sig(DDC).
    weighted: weight of log(ttc sig(TTC) + progress sig(EP) + lane_keeping sig(LK)).
    ttc, progress, lane_keeping: the weights inside that logarithm.
  """

  imitation: float = 0.01
  traffic_light: float = 0.1
  collision: float = 0.5
  drivable_area: float = 0.5
  driving_direction: float = 0.5
  weighted: float = 3.0
  ttc: float = 5.0
  progress: float = 5.0
  lane_keeping: float = 2.0

  def __post_init__(self):
    for f in dataclasses.fields(self):
      value = getattr(self, f.name)
      if not np.isfinite(value) or value < 0:
        raise ValueError(f"SelectionWeights.{f.name} must be finite and >= 0, got {value!r}")
    if self.ttc + self.progress + self.lane_keeping <= 0:
      raise ValueError("SelectionWeights.ttc + progress + lane_keeping must be positive")


def selection_score(
  logits: Mapping[str, Array], weights: SelectionWeights = SelectionWeights()
) -> Array:
  """The GTRS selection score of every candidate.

  Args:
    logits: `METRICS` and `IMITATION` logits, each (..., K).
    weights: the score's weights.

  Returns:
    (..., K) float32 scores; the imitation softmax runs over the K axis.
  """
  missing = [k for k in (*METRICS, IMITATION) if k not in logits]
  if missing:
    raise ValueError(f"selection_score needs logits for {missing}; got {sorted(logits)}")
  lg = {k: jnp.asarray(v, jnp.float32) for k, v in logits.items()}
  sig = jax.nn.sigmoid
  w = weights
  weighted = (
    w.ttc * sig(lg["time_to_collision_within_bound"])
    + w.progress * sig(lg["ego_progress"])
    + w.lane_keeping * sig(lg["lane_keeping"])
  )
  return (
    w.imitation * jax.nn.log_softmax(lg[IMITATION], axis=-1)
    + w.traffic_light * jax.nn.log_sigmoid(lg["traffic_light_compliance"])
    + w.collision * jax.nn.log_sigmoid(lg["no_at_fault_collisions"])
    + w.drivable_area * jax.nn.log_sigmoid(lg["drivable_area_compliance"])
    + w.driving_direction * jax.nn.log_sigmoid(lg["driving_direction_compliance"])
    + w.weighted * jnp.log(weighted)
  )


def check_candidates(candidates: str) -> None:
  """Raises ValueError naming the allowed values when `candidates` is not one of them."""
  if candidates not in CANDIDATES:
    raise ValueError(
      f"scorer candidates must be one of {CANDIDATES} (scorer.candidates), got {candidates!r}"
    )


def select(scores: Array, *, num_vocab: int, candidates: Candidates) -> Array:
  """Index of the chosen candidate of each scene.

  Args:
    scores: (B, K) selection scores, K = V + P laid out [vocabulary, proposals].
    num_vocab: V (0 when only proposals were scored); static.
    candidates: "proposals" (argmax over the P proposals, the paper's algorithm),
      "proposals+vocab" (over all K, as GTRS) or "vocab" (over the V vocabulary entries);
      static.

  Returns:
    (B,) int32 index into the K axis (>= V for "proposals", < V for "vocab"); the proposal
    index is `index - num_vocab`.
  """
  check_candidates(candidates)
  k = scores.shape[-1]
  if candidates == "vocab":
    if not 0 < num_vocab <= k:
      raise ValueError(f'candidates="vocab" needs vocabulary entries, got num_vocab={num_vocab}')
    return jnp.argmax(scores[..., :num_vocab], axis=-1).astype(jnp.int32)
  if not 0 <= num_vocab < k:
    raise ValueError(f"num_vocab={num_vocab} leaves no proposal among {k} candidates")
  if candidates == "proposals":
    return (jnp.argmax(scores[..., num_vocab:], axis=-1) + num_vocab).astype(jnp.int32)
  return jnp.argmax(scores, axis=-1).astype(jnp.int32)


def gather_candidates(trajectories: Array, index: Array) -> Array:
  """trajectories (B, K, T, 3), index (B,) -> the chosen (B, T, 3)."""
  return jnp.take_along_axis(trajectories, index[:, None, None, None], axis=1)[:, 0]


@flax.struct.dataclass
class ProposalScores:
  """What the scorer says about one batch of scenes' proposals.

  Attributes:
    scores: (B, K) selection scores of [vocabulary, proposals] (K = V + P).
    probabilities: per metric of `METRICS`, (B, K) sigmoid of its logit.
    index: (B,) chosen candidate (into K).
    proposal_index: (B,) the chosen proposal (index - V); -1 where a vocabulary entry won
      ("proposals+vocab" only).
    trajectory: (B, 8, 3) the chosen trajectory at 2 Hz (a proposal is returned as given).
    trajectory_10hz: (B, 40, 3) the chosen trajectory at 10 Hz.
    num_vocab: V, the vocabulary entries in front of the proposals (static).
  """

  scores: Array
  probabilities: dict
  index: Array
  proposal_index: Array
  trajectory: Array
  trajectory_10hz: Array
  num_vocab: int = flax.struct.field(pytree_node=False, default=0)

  @property
  def proposal_scores(self) -> Array:
    """(B, P) selection scores of the proposals (for proposals.npz)."""
    return self.scores[:, self.num_vocab :]


def score_proposals(
  model,
  images: Array,
  status: Array,
  proposals: Array,
  vocabulary: Array | None = None,
  *,
  candidates: Candidates = "proposals",
  weights: SelectionWeights = SelectionWeights(),
) -> ProposalScores:
  """Scores the planner's proposals of a batch of scenes and picks one per scene (jit it).

  The wiring point for `sampler.selection = "scorer"`: the sampler's proposals go in, the
  chosen trajectory and every proposal's score come out.

  Args:
    model: a `scorer.model.ScorerModel` (merge its graphdef and params inside jit).
    images: (B, F, V, H, W, 3) uint8 panoramas, as the feature cache stores them.
    status: (B, 8) driving command, velocity, acceleration.
    proposals: (B, P, 8, 3) local poses at 2 Hz (P = 0 for "vocab").
    vocabulary: (V, 40, 3) vocabulary scored with the proposals (GTRS scores both), or None.
    candidates: "proposals", "proposals+vocab" or "vocab" (static).
    weights: the selection score's weights.

  Returns:
    The scores and the choice.
  """
  check_candidates(candidates)
  proposals_10hz = interpolate_to_10hz(proposals)
  b = proposals.shape[0]
  if vocabulary is None:
    num_vocab = 0
    cand = proposals_10hz
  else:
    vocabulary = jnp.asarray(vocabulary, proposals_10hz.dtype)
    num_vocab = vocabulary.shape[0]
    cand = jnp.concatenate(
      [jnp.broadcast_to(vocabulary, (b, *vocabulary.shape)), proposals_10hz], axis=1
    )
  if candidates != "proposals" and num_vocab == 0:
    raise ValueError(f"candidates={candidates!r} needs a vocabulary (the scorer run's)")
  logits = model(images, status, cand)
  scores = selection_score(logits, weights)
  index = select(scores, num_vocab=num_vocab, candidates=candidates)
  chosen_10hz = gather_candidates(cand, index)
  proposal_index = jnp.where(index >= num_vocab, index - num_vocab, -1)
  if proposals.shape[1]:
    chosen_proposal = gather_candidates(proposals, jnp.maximum(proposal_index, 0))
    trajectory = jnp.where(
      (proposal_index >= 0)[:, None, None], chosen_proposal, to_2hz(chosen_10hz)
    )
  else:
    trajectory = to_2hz(chosen_10hz)
  return ProposalScores(
    scores=scores,
    probabilities={k: jax.nn.sigmoid(logits[k]) for k in METRICS},
    index=index,
    proposal_index=proposal_index.astype(jnp.int32),
    trajectory=trajectory,
    trajectory_10hz=chosen_10hz,
    num_vocab=num_vocab,
  )
