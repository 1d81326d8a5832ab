"""Confidence intervals for scores over seeds and tokens: a two-level bootstrap, paired or not.

A result of an ablation is a (S, N) array: S training seeds, N tokens (NaN where a token has no
value, e.g. a failed token or a weightless EC). Its point estimate is the mean over seeds of the
per-seed token means. The bootstrap resamples seeds and, independently, tokens (the same token
draw for every seed, so a token's difficulty counts once), and takes the percentile interval of
the resampled estimates. Two rows of one ablation are compared by resampling both with the same
seed and token indices, so the interval is the paired difference's, as the tokens are shared.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np


@dataclasses.dataclass(frozen=True)
class Interval:
  """A point estimate and its bootstrap percentile interval."""

  mean: float
  low: float
  high: float

  def format(self, scale: float = 100.0, digits: int = 1) -> str:
    """`"62.6 [60.1, 65.0]"` (scaled, e.g. EPDMS in points)."""
    f = f"{{:.{digits}f}}"
    return (
      f"{f.format(scale * self.mean)} [{f.format(scale * self.low)}, {f.format(scale * self.high)}]"
    )


def seed_token_mean(values: np.ndarray) -> float:
  """Mean over seeds of each seed's mean over its finite tokens; (S, N) -> scalar."""
  values = np.asarray(values, np.float64)
  return float(np.nanmean(np.nanmean(values, axis=1)))


def _check(values: np.ndarray, name: str) -> np.ndarray:
  values = np.asarray(values, np.float64)
  if values.ndim != 2 or values.shape[0] < 1 or values.shape[1] < 1:
    raise ValueError(
      f"{name} must be (seeds, tokens) with at least one of each, got {values.shape}"
    )
  if not np.isfinite(values).any(axis=1).all():
    raise ValueError(f"{name}: a seed has no finite token value")
  return values


def _resampled_means(
  values: np.ndarray, seed_idx: np.ndarray, token_idx: np.ndarray, chunk: int = 64
) -> np.ndarray:
  """(B,) estimates of `values` (S, N) under B draws of seed (B, S) and token (B, N) indices."""
  out = np.empty(len(seed_idx))
  for start in range(0, len(seed_idx), chunk):
    s = seed_idx[start : start + chunk]
    t = token_idx[start : start + chunk]
    picked = values[s[:, :, None], t[:, None, :]]  # (b, S, N)
    with warnings.catch_warnings():
      # a draw may pick only NaN tokens of a seed: that seed drops out of the draw's mean
      warnings.simplefilter("ignore", RuntimeWarning)
      out[start : start + chunk] = np.nanmean(np.nanmean(picked, axis=2), axis=1)
  return out


def _draws(shape: tuple[int, int], num_samples: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
  rng = np.random.default_rng(seed)
  s, n = shape
  return rng.integers(0, s, (num_samples, s)), rng.integers(0, n, (num_samples, n))


def _interval(point: float, samples: np.ndarray, confidence: float) -> Interval:
  samples = samples[np.isfinite(samples)]
  alpha = 100.0 * (1.0 - confidence) / 2.0
  low, high = np.percentile(samples, [alpha, 100.0 - alpha]) if len(samples) else (np.nan,) * 2
  return Interval(point, float(low), float(high))


def bootstrap_interval(
  values: np.ndarray, *, num_samples: int = 2000, confidence: float = 0.95, seed: int = 0
) -> Interval:
  """The seed-and-token bootstrap interval of `seed_token_mean(values)`.

  Args:
    values: (S, N) scores of S seeds on N tokens (NaN: no value).
    num_samples: bootstrap draws.
    confidence: the interval's coverage.
    seed: the draws' random seed (fixed: a rerun gives the same interval).
  """
  values = _check(values, "values")
  seeds, tokens = _draws(values.shape, num_samples, seed)
  return _interval(seed_token_mean(values), _resampled_means(values, seeds, tokens), confidence)


def paired_difference(
  values: np.ndarray,
  reference: np.ndarray,
  *,
  num_samples: int = 2000,
  confidence: float = 0.95,
  seed: int = 0,
) -> Interval:
  """`values - reference` with the interval of the paired bootstrap (same seeds, same tokens).

  Args:
    values, reference: (S, N) on the same tokens in the same order, seed i of one paired with
      seed i of the other.
  """
  values, reference = _check(values, "values"), _check(reference, "reference")
  if values.shape != reference.shape:
    raise ValueError(f"paired rows need equal shapes, got {values.shape} and {reference.shape}")
  seeds, tokens = _draws(values.shape, num_samples, seed)
  diff = _resampled_means(values, seeds, tokens) - _resampled_means(reference, seeds, tokens)
  return _interval(seed_token_mean(values) - seed_token_mean(reference), diff, confidence)
