"""Trajectory simulation of NAVSIM's PDM scorer: interpolation, batched LQR tracker, bicycle.

The planner's 8 poses at 0.5 s are linearly interpolated (headings unwrapped) to 41 poses at
0.1 s, then tracked by the two-stage LQR controller of nuPlan/NAVSIM (`batch_lqr.py`) and
propagated by the kinematic bicycle model with first-order actuator lags
(`batch_kinematic_bicycle.py`). All constants are NAVSIM's defaults.

Shapes: P proposals (any leading batch shape works), T = 41 states, 11 state channels
(`StateIndex`). Everything is float64: the scorer compares values against thresholds with
strict inequalities, so it keeps NAVSIM's precision. The 40 simulation steps are a recurrence,
vectorized over all proposals of all scenes; it runs as one jitted float64 XLA loop on the CPU
(`_track`), everything around it in numpy.
"""

from __future__ import annotations

import dataclasses
import enum
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from drivefuture_jax.geometry import local_to_global, normalize_angle, principal_value


class StateIndex(enum.IntEnum):
  """Channels of a simulated ego state (NAVSIM `StateIndex`)."""

  X = 0
  Y = 1
  HEADING = 2
  VELOCITY_X = 3
  VELOCITY_Y = 4
  ACCELERATION_X = 5
  ACCELERATION_Y = 6
  STEERING_ANGLE = 7
  STEERING_RATE = 8
  ANGULAR_VELOCITY = 9
  ANGULAR_ACCELERATION = 10


NUM_STATE = len(StateIndex)


@dataclasses.dataclass(frozen=True, kw_only=True)
class VehicleParameters:
  """Ego geometry of nuPlan's `get_pacifica_parameters()` (metres)."""

  width: float = 1.1485 * 2.0
  front_length: float = 4.049
  rear_length: float = 1.127
  wheel_base: float = 3.089
  cog_position_from_rear_axle: float = 1.67
  height: float = 1.777

  @property
  def length(self) -> float:
    return self.front_length + self.rear_length

  @property
  def rear_axle_to_center(self) -> float:
    """Longitudinal offset of the box centre ahead of the rear axle (1.461 m)."""
    return self.front_length - self.length / 2.0


PACIFICA = VehicleParameters()


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrackerConfig:
  """LQR tracker constants (`BatchLQRTracker` defaults, identical in NAVSIM v1 and v2)."""

  q_longitudinal: float = 10.0
  r_longitudinal: float = 1.0
  q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)
  r_lateral: float = 1.0
  discretization_time: float = 0.1
  tracking_horizon: int = 10
  jerk_penalty: float = 1e-4
  curvature_rate_penalty: float = 1e-2
  stopping_proportional_gain: float = 0.5
  stopping_velocity: float = 0.2

  def __post_init__(self):
    if self.tracking_horizon <= 1:
      raise ValueError(f"tracking_horizon must be > 1, got {self.tracking_horizon}")
    if self.discretization_time <= 0:
      raise ValueError(f"discretization_time must be > 0, got {self.discretization_time}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class BicycleConfig:
  """Kinematic bicycle constants (`BatchKinematicBicycleModel` defaults)."""

  max_steering_angle: float = np.pi / 3.0
  accel_time_constant: float = 0.2
  steering_angle_time_constant: float = 0.05


INITIAL_CURVATURE_PENALTY = 1e-10


def navsim_times_us(start_us: int, offsets_s: np.ndarray) -> np.ndarray:
  """Microsecond times as NAVSIM computes them: `int((offset + start.time_s) * 1e6)`.

  The start is a float of seconds since the epoch (`TimePoint.time_s`, resolution about 0.2 us),
  so the times fall up to a microsecond off the exact grid; NAVSIM samples trajectories there.

  Args:
    start_us: start time in microseconds.
    offsets_s: (N,) offsets in seconds.

  Returns:
    (N,) int64 microseconds.
  """
  start_s = int(start_us) * 1e-6
  return ((np.asarray(offsets_s, dtype=np.float64) + start_s) * 1e6).astype(np.int64)


def _interp_in_time(node_us: np.ndarray, node_poses: np.ndarray, sample_us: np.ndarray):
  """nuPlan's `InterpolatedTrajectory`: scipy's linear interp1d over time (headings unwrapped).

  Args:
    node_us: (N,) node times; node_poses: (..., N, 3); sample_us: (S,) times within the nodes.

  Returns:
    (..., S, 3) poses.
  """
  x = np.asarray(node_us, dtype=np.float64)
  xs = np.asarray(sample_us, dtype=np.float64)
  hi = np.clip(np.searchsorted(x, xs), 1, len(x) - 1)
  lo = hi - 1
  y = np.concatenate([node_poses[..., :2], np.unwrap(node_poses[..., 2:], axis=-2)], axis=-1)
  y_lo, y_hi = y[..., lo, :], y[..., hi, :]
  slope = (y_hi - y_lo) / (x[hi] - x[lo])[:, None]
  out = slope * (xs - x[lo])[:, None] + y_lo
  out[..., 2] = principal_value(out[..., 2])
  return out


def navsim_sample_times_us(start_us: int, end_us: int, num_states: int = 41, dt: float = 0.1):
  """The 0.1 s sample times of `get_trajectory_as_array`, clipped to [start_us, end_us]."""
  offsets = np.arange(0.0, (num_states - 1) * dt + dt, dt)
  return np.clip(navsim_times_us(start_us, offsets), start_us, end_us)


def resample_reference(poses: np.ndarray, start_us: int, *, dt: float = 0.1, num_states: int = 41):
  """PDM-Closed's poses (nodes every `dt` from `start_us`) at NAVSIM's sample times: (T, 3)."""
  node_us = int(start_us) + np.arange(poses.shape[-2], dtype=np.int64) * int(dt * 1e6)
  return _interp_in_time(node_us, poses, navsim_sample_times_us(start_us, node_us[-1], num_states))


def interpolate_poses(
  poses: np.ndarray,
  initial_pose: np.ndarray,
  *,
  interval: float = 0.5,
  num_states: int = 41,
  start_us: int | None = None,
) -> np.ndarray:
  """Samples [initial pose] + poses at 0.1 s steps, as NAVSIM's `InterpolatedTrajectory`.

  x and y are linear in time; headings are unwrapped, interpolated linearly and wrapped again.
  Times past the last pose are clamped to it.

  Args:
    poses: (..., N, 3) global poses at `interval` spacing, starting one interval after t = 0.
    initial_pose: (..., 3) global pose at t = 0.
    interval: seconds between the given poses.
    num_states: number of 0.1 s samples, starting at t = 0.

    start_us: timestamp of t = 0: sample where NAVSIM does (`navsim_times_us`: the pose times
      `_get_fixed_timesteps` gives, the 0.1 s times of `get_trajectory_as_array`); None samples
      the exact grid.

  Returns:
    (..., num_states, 3) global poses.
  """
  full = np.concatenate([initial_pose[..., None, :], poses], axis=-2)
  n = full.shape[-2]
  if start_us is not None:
    offsets = np.arange(0.0, (n - 1) * interval, interval) + interval
    node_us = np.concatenate([[int(start_us)], navsim_times_us(start_us, offsets)])
    sample_us = navsim_sample_times_us(start_us, node_us[-1], num_states)
    return _interp_in_time(node_us, full, sample_us)
  t = np.arange(num_states) * 0.1 / interval
  t = np.clip(t, 0.0, n - 1)
  lo = np.minimum(np.floor(t + 1e-9).astype(np.int64), n - 2)
  frac = t - lo
  heading = np.unwrap(full[..., 2], axis=-1)
  xyh = np.concatenate([full[..., :2], heading[..., None]], axis=-1)
  a = xyh[..., lo, :]
  b = xyh[..., lo + 1, :]
  out = a + (b - a) * frac[:, None]
  out[..., 2] = principal_value(out[..., 2])
  return out


def _generate_profile(initial: np.ndarray, derivatives: np.ndarray, dt: float) -> np.ndarray:
  """Integrates derivatives from an initial value: (...,), (..., M) -> (..., M + 1)."""
  cumsum = np.cumsum(derivatives * dt, axis=-1)
  zeros = np.zeros(cumsum.shape[:-1] + (1,))
  return initial[..., None] + np.concatenate([zeros, cumsum], axis=-1)


@functools.lru_cache(maxsize=16)
def _profile_design(m: int, dt: float) -> np.ndarray:
  """(m, m) design matrix D of an integrated profile: value_j = D[j] . (x_0, rate_1 .. rate_m-1).

  D[j, 0] = dt and D[j, k] = dt^2 for 1 <= k <= j: the displacement of step j is
  dt * (v_0 + dt * sum_{k<=j} rate_k) (velocity fit), and the heading change is the same
  expression times the step's velocity (curvature fit).
  """
  design = np.tril(np.ones((m, m))) * dt**2
  design[:, 0] = dt
  return design


def navsim_jerk_band(rows: int) -> np.ndarray:
  """The "banded difference matrix" of NAVSIM's velocity fit, quirk included: (rows, rows + 1).

  NAVSIM's `batch_lqr_utils._make_banded_difference_matrix` assigns `[:, 1:] = I` and then
  `[:, :-1] = -I`; the second assignment overwrites the +1 band, so the "jerk" penalty acts on
  -I plus a single +1 in the last row's last column, not on differences of accelerations. We copy
  the quirk on purpose: scores must equal the leaderboard's, and a true difference matrix moves
  the fitted velocities by up to 0.07 m/s (enough to flip comfort bounds).
  """
  band = np.zeros((rows, rows + 1))
  band[:, 1:] = np.eye(rows)
  band[:, :-1] = -np.eye(rows)
  return band


@functools.lru_cache(maxsize=16)
def _velocity_fit_operator(m: int, dt: float, jerk_penalty: float) -> np.ndarray:
  """(m, m) matrix G with solution = projected_displacement @ G.T for the velocity fit.

  The velocity design rows of step j are (cos h_j, sin h_j) * D[j]; as cos^2 + sin^2 = 1 the
  normal matrix D^T D + jerk_penalty R^T R does not depend on the headings, and the right-hand
  side is D^T p with p_j = cos h_j dx_j + sin h_j dy_j. R is NAVSIM's (`navsim_jerk_band`).
  """
  design = _profile_design(m, dt)
  r_mat = np.concatenate([np.zeros((m - 2, 1)), navsim_jerk_band(m - 2)], axis=1)
  normal = design.T @ design + jerk_penalty * (r_mat.T @ r_mat)
  # Positive definite (condition far below pinv's cut-off): the solve equals the pseudo-inverse.
  op = np.linalg.solve(normal, design.T)
  op.setflags(write=False)
  return op


def fit_velocity_curvature_profiles(
  poses: np.ndarray,
  *,
  dt: float = 0.1,
  jerk_penalty: float = 1e-4,
  curvature_rate_penalty: float = 1e-2,
) -> tuple[np.ndarray, np.ndarray]:
  """Regularised least-squares velocity and curvature profiles of a pose sequence.

  Same problem as nuPlan's `get_velocity_curvature_profiles_with_derivatives_from_poses`
  (jerk-penalised velocity fit, then curvature-rate-penalised curvature fit), solved from the
  normal equations. The velocity fit's normal matrix is heading-free, so its inverse is shared
  by all rows; the curvature fit's normal matrix D^T diag(v^2) D + Q is assembled from suffix
  sums of v^2, (D^T diag(v^2) D)[k, l] = w_k w_l sum_{i >= max(k, l)} v_i^2.

  Args:
    poses: (B, N, 3) poses at `dt` spacing.

  Returns:
    velocity (B, N - 1) and curvature (B, N - 1) profiles.
  """
  m = poses.shape[1] - 1
  diff = np.diff(poses, axis=1)
  dheading = normalize_angle(diff[..., 2])
  heading = poses[:, :-1, 2]
  projected = np.cos(heading) * diff[..., 0] + np.sin(heading) * diff[..., 1]
  sol = projected @ _velocity_fit_operator(m, float(dt), float(jerk_penalty)).T
  velocity = _generate_profile(sol[:, 0], sol[:, 1:], dt)

  # Curvature fit: dheading_i = v_i * D[i] . (kappa_0, kappa_rate_1 ..).
  design = _profile_design(m, float(dt))
  weight = design[-1]  # w_0 = dt, w_k = dt^2
  v2 = velocity * velocity
  suffix = np.cumsum(v2[:, ::-1], axis=1)[:, ::-1]
  k = np.arange(m)
  upper = np.maximum(k[:, None], k[None, :])
  ctc = suffix[:, upper] * np.outer(weight, weight)[None]
  diag = np.full(m, curvature_rate_penalty)
  diag[0] = INITIAL_CURVATURE_PENALTY
  ctc[:, k, k] += diag
  rhs = (velocity * dheading) @ design
  csol = np.linalg.solve(ctc, rhs[..., None])[..., 0]
  curvature = _generate_profile(csol[:, 0], csol[:, 1:], dt)
  return velocity, curvature


@functools.lru_cache(maxsize=16)
def _lateral_operators(horizon: int, dt: float, wheel_base: float):
  """Constant matrices of the closed-form lateral LQR with linearly ramped velocities.

  Over the tracking horizon the linearisation velocities are v_k = v0 + u k (u = a dt), so
  every horizon sum of the closed form is a polynomial in (v0, u). With the monomials
  m = (v0, u, v0^2, u v0, u^2):
    (a01, a12, a02, b0, b1) = m @ lin,
    (g1 | g0) terms = m * (kappa_window @ curv),
  where a01, a12, a02 are the state-transition entries, b0, b1 the input entries and g0, g1 the
  affine (curvature) terms of the horizon product, as in nuPlan's `_compute_linear_system`.

  Returns:
    lin (5, 5) and curv (H, 5).
  """
  c, wb = dt, wheel_base
  k = np.arange(horizon, dtype=np.float64)
  n_after = horizon - 1 - k  # number of j > k
  s_after = k.sum() - np.cumsum(k)  # sum of j > k
  mixed = s_after + k * n_after
  # total_v = H v0 + S1 u; total_pair = P0 v0^2 + P1 u v0 + P2 u^2.
  s1 = k.sum()
  p0, p1, p2 = n_after.sum(), mixed.sum(), (k * s_after).sum()
  # sum_k w_after_k = sum_m m pair_m; sum_k v_after_k = P0 v0 + S2 u.
  q0, q1, q2 = (k * n_after).sum(), (k * mixed).sum(), (k * k * s_after).sum()
  s2 = s_after.sum()
  lin = np.zeros((5, 5))
  lin[0, 0], lin[1, 0] = c * horizon, c * s1  # a01 = c total_v
  lin[0, 1], lin[1, 1] = c * horizon / wb, c * s1 / wb  # a12 = c total_v / L
  lin[2:, 2] = c**2 / wb * np.array([p0, p1, p2])  # a02 = c^2 / L total_pair
  lin[2:, 3] = c**3 / wb * np.array([q0, q1, q2])  # b0
  lin[0, 4], lin[1, 4] = c**2 / wb * p0, c**2 / wb * s2  # b1
  # g1 = -c sum kappa_k v_k; g0 = -c^2 sum kappa_k pair_k.
  curv = np.stack(
    [-c * np.ones(horizon), -c * k, -(c**2) * n_after, -(c**2) * mixed, -(c**2) * k * s_after],
    axis=1,
  )
  lin.setflags(write=False)
  curv.setflags(write=False)
  return lin, curv


def _lateral_lqr(
  lat_err,
  head_err,
  steer,
  monomials,
  curv_terms,
  lin,
  *,
  horizon_time: float,
  q_lateral: tuple[float, float, float],
  r_lateral: float,
):
  """One-step lateral LQR over the tracking horizon, in closed form.

  The horizon product of the Euler-discretised lateral dynamics
  S_k = I + dt v_k E01 + (dt v_k / L) E12 has only terms up to second order, because products of
  three strictly upper-triangular 3x3 matrices vanish; with v_k linear in k all of its sums are
  polynomials in (v0, u) (see `_lateral_operators`). Operators only, so numpy and jax arrays
  both work (`_track` runs it under jit).

  Args:
    lat_err, head_err, steer: (B,) initial lateral error, heading error, steering angle.
    monomials: (B, 5) (v0, u, v0^2, u v0, u^2).
    curv_terms: (B, 5) curvature sums of the step (a row of `kappa_window @ curv`).
    lin: (5, 5) from `_lateral_operators`.
    horizon_time: H dt, the steering angle's input gain.

  Returns:
    (B,) steering-rate commands.
  """
  xp = jnp if isinstance(lat_err, jax.Array) else np
  sys = monomials @ lin
  a01, a12, a02, b0, b1 = sys[:, 0], sys[:, 1], sys[:, 2], sys[:, 3], sys[:, 4]
  g = monomials * curv_terms
  g1 = g[:, 0] + g[:, 1]
  g0 = g[:, 2] + g[:, 3] + g[:, 4]
  e0 = lat_err + a01 * head_err + a02 * steer + g0
  e1 = normalize_angle(head_err + a12 * steer + g1, xp)
  q0, q1, q2 = q_lateral
  den = q0 * b0 * b0 + q1 * b1 * b1 + r_lateral
  tail = q0 * b0 * e0 + q1 * b1 * e1
  if q2:
    b2 = horizon_time
    den = den + q2 * b2 * b2
    tail = tail + q2 * b2 * normalize_angle(steer, xp)
  return -tail / den


@functools.partial(jax.jit, static_argnames=("tracker", "bicycle", "wheel_base"))
def _track(
  init,
  ref_x,
  ref_y,
  ref_h,
  ref_sin,
  ref_cos,
  v_ref,
  curv_terms,
  lin,
  *,
  tracker,
  bicycle,
  wheel_base,
):
  """The 40-step recurrence of LQR tracking and bicycle propagation, one XLA loop.

  Args:
    init: (B, 11) initial states.
    ref_x, ref_y, ref_h, ref_sin, ref_cos, v_ref: (T - 1, B) reference of each step.
    curv_terms: (T - 1, B, 5) curvature sums of each step's horizon.
    lin: (5, 5) from `_lateral_operators`.

  Returns:
    (T - 1, B, 7): x, y, heading, velocity, acceleration, steering rate, steering angle.
  """
  dt = tracker.discretization_time
  gain_b = tracker.tracking_horizon * dt
  lqr_gain = (
    -1.0
    / (gain_b * tracker.q_longitudinal * gain_b + tracker.r_longitudinal)
    * gain_b
    * tracker.q_longitudinal
  )
  stop_gain = -tracker.stopping_proportional_gain
  accel_gain = dt / (dt + bicycle.accel_time_constant)
  steer_gain = dt / (dt + bicycle.steering_angle_time_constant)
  max_steer = bicycle.max_steering_angle

  def step(state, ref):
    x, y, h, v, accel, steer = state
    rx, ry, rh, rsin, rcos, vr, curv = ref
    # Initial tracking errors in the reference frame.
    dx, dy = x - rx, y - ry
    lat_err = -dx * rsin + dy * rcos
    head_err = normalize_angle(h - rh, jnp)
    dv = v - vr
    stop = (vr <= tracker.stopping_velocity) & (v <= tracker.stopping_velocity)
    accel_cmd = jnp.where(stop, stop_gain * dv, lqr_gain * dv)
    u = accel_cmd * dt
    monomials = jnp.stack([v, u, v * v, u * v, u * u], axis=1)
    steer_rate_cmd = _lateral_lqr(
      lat_err,
      head_err,
      steer,
      monomials,
      curv,
      lin,
      horizon_time=gain_b,
      q_lateral=tracker.q_lateral,
      r_lateral=tracker.r_lateral,
    )
    steer_rate_cmd = jnp.where(stop, 0.0, steer_rate_cmd)

    # Bicycle model with first-order lags on the commands.
    new_accel = accel + accel_gain * (accel_cmd - accel)
    ideal_steer = steer + dt * steer_rate_cmd
    new_steer_rate = (steer + steer_gain * (ideal_steer - steer) - steer) / dt
    yaw_rate = v * jnp.tan(steer) / wheel_base
    x = x + v * jnp.cos(h) * dt
    y = y + v * jnp.sin(h) * dt
    h = principal_value(h + yaw_rate * dt)
    v = v + new_accel * dt
    steer = jnp.minimum(jnp.maximum(steer + new_steer_rate * dt, -max_steer), max_steer)
    out = jnp.stack([x, y, h, v, new_accel, new_steer_rate, steer], axis=-1)
    return (x, y, h, v, new_accel, steer), out

  state = tuple(
    init[:, i]
    for i in (
      StateIndex.X,
      StateIndex.Y,
      StateIndex.HEADING,
      StateIndex.VELOCITY_X,
      StateIndex.ACCELERATION_X,
      StateIndex.STEERING_ANGLE,
    )
  )
  _, out = lax.scan(step, state, (ref_x, ref_y, ref_h, ref_sin, ref_cos, v_ref, curv_terms))
  return out


def _row_bucket(b: int) -> int:
  """Padded row count: powers of two up to 8, then multiples of 8, so calls share programs."""
  return max(1, 1 << max(b - 1, 0).bit_length()) if b <= 8 else -(-b // 8) * 8


def simulate(
  reference: np.ndarray,
  initial_state: np.ndarray,
  *,
  tracker: TrackerConfig = TrackerConfig(),
  bicycle: BicycleConfig = BicycleConfig(),
  vehicle: VehicleParameters = PACIFICA,
) -> np.ndarray:
  """Tracks reference poses with the LQR controller and the kinematic bicycle model.

  Everything that does not depend on the simulated state (velocity and curvature profiles,
  reference trigonometry, lookahead velocities, curvature sums of each horizon) is computed in
  numpy before the recurrence; the recurrence itself is one jitted float64 XLA loop on the CPU
  (`_track`), as 40 steps of small numpy operations cost far more in dispatch than in
  arithmetic. Rows are padded (`_row_bucket`) so that calls share compiled programs. The derived
  channels (yaw rate, yaw acceleration) are filled in after it.

  Args:
    reference: (B, T, 3) global reference poses at 0.1 s, T = 41 (index 0 is t = 0).
    initial_state: (B, 11) or (11,) initial ego state (`StateIndex` channels).

  Returns:
    (B, T, 11) simulated states; index 0 is the initial state.
  """
  reference = np.asarray(reference, dtype=np.float64)
  b, t, _ = reference.shape
  dt = tracker.discretization_time
  horizon = tracker.tracking_horizon
  wheel_base = vehicle.wheel_base
  init = np.broadcast_to(np.asarray(initial_state, dtype=np.float64), (b, NUM_STATE))
  states = np.zeros((b, t, NUM_STATE))
  states[:, 0] = init
  if b == 0 or t < 2:
    return states
  velocity_profile, curvature_profile = fit_velocity_curvature_profiles(
    reference,
    dt=dt,
    jerk_penalty=tracker.jerk_penalty,
    curvature_rate_penalty=tracker.curvature_rate_penalty,
  )
  n_prof = velocity_profile.shape[1]
  steps = np.arange(t - 1)
  ref_idx = np.minimum(steps + horizon, n_prof - 1)
  curv_idx = np.minimum(steps[:, None] + np.arange(horizon)[None], ref_idx[:, None])
  lin, curv_op = _lateral_operators(horizon, float(dt), float(wheel_base))
  pad = _row_bucket(b) - b
  rows = np.concatenate([np.arange(b), np.zeros(pad, dtype=np.int64)]) if pad else slice(None)
  reference = reference[rows]
  v_ref = velocity_profile[rows][:, ref_idx].T  # (T - 1, B)
  curv_terms = np.moveaxis(curvature_profile[rows][:, curv_idx] @ curv_op, 1, 0)  # (T-1, B, 5)
  ref_h = reference[:, :-1, 2].T
  # The scorer is host code: small sequential updates run best on the CPU, whatever the default
  # device of the process.
  with jax.enable_x64(True), jax.default_device(jax.devices("cpu")[0]):
    out = np.asarray(
      _track(
        init[rows],
        reference[:, :-1, 0].T,
        reference[:, :-1, 1].T,
        ref_h,
        np.sin(ref_h),
        np.cos(ref_h),
        v_ref,
        curv_terms,
        lin,
        tracker=tracker,
        bicycle=bicycle,
        wheel_base=float(wheel_base),
      )
    )[:, :b]
  rest = states[:, 1:]
  for k, channel in enumerate(
    (
      StateIndex.X,
      StateIndex.Y,
      StateIndex.HEADING,
      StateIndex.VELOCITY_X,
      StateIndex.ACCELERATION_X,
      StateIndex.STEERING_RATE,
      StateIndex.STEERING_ANGLE,
    )
  ):
    rest[..., channel] = out[..., k].T
  rest[..., StateIndex.ANGULAR_VELOCITY] = (
    rest[..., StateIndex.VELOCITY_X] * np.tan(rest[..., StateIndex.STEERING_ANGLE]) / wheel_base
  )
  rest[..., StateIndex.ANGULAR_ACCELERATION] = (
    np.diff(states[..., StateIndex.ANGULAR_VELOCITY], axis=1) / dt
  )
  return states


def simulate_local_trajectories(
  poses: np.ndarray,
  ego_state: np.ndarray,
  *,
  interval: float = 0.5,
  num_states: int = 41,
  **kwargs,
) -> np.ndarray:
  """Simulates planner outputs given in the local rear-axle frame of the ego.

  Args:
    poses: (P, N, 3) local (x, y, heading) poses at `interval` spacing.
    ego_state: (11,) global initial ego state.
    interval: seconds between poses (0.5 for NAVSIM trajectories).
    num_states: simulated states including t = 0 (41 for 4 s).

  Returns:
    (P, num_states, 11) simulated global states.
  """
  poses = np.asarray(poses, dtype=np.float64)
  if poses.ndim != 3 or poses.shape[-1] != 3:
    raise ValueError(f"poses must be (P, N, 3) local (x, y, heading), got shape {poses.shape}")
  origin = np.asarray(ego_state[:3], dtype=np.float64)
  global_poses = local_to_global(poses, origin)
  reference = interpolate_poses(
    global_poses,
    np.broadcast_to(origin, (poses.shape[0], 3)),
    interval=interval,
    num_states=num_states,
  )
  return simulate(reference, ego_state, **kwargs)
