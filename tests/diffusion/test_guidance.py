"""PFG weight envelopes against an independent numpy version of the paper's equations, and their
tabulation at the sampler's steps."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivefuture_jax.diffusion.guidance import PFGSchedule, StepWeights, progress, step_weights


def np_w_kin(r, w_max=1.5, rho=0.7):
  return w_max * math.cos(math.pi * r / (2 * rho)) if r < rho else 0.0


def np_w_tw(r, w_max=2.5, nu=0.3):
  return w_max / 2 * (1 - math.cos(math.pi * (r - nu) / (1 - nu))) if r > nu else 0.0


@pytest.mark.parametrize("r", [0.0, 0.1, 0.299, 0.3, 0.301, 0.5, 0.699, 0.7, 0.701, 0.9, 1.0])
def test_envelopes_match_equations(r):
  s = PFGSchedule()
  np.testing.assert_allclose(float(s.w_kin(r)), np_w_kin(r), atol=1e-6)
  np.testing.assert_allclose(float(s.w_tw(r)), np_w_tw(r), atol=1e-6)


def test_envelope_landmarks():
  s = PFGSchedule()
  assert float(s.w_kin(0.0)) == pytest.approx(1.5)
  assert float(s.w_tw(1.0)) == pytest.approx(2.5)
  assert float(s.w_kin(0.7)) == 0.0 and float(s.w_tw(0.3)) == 0.0
  # continuous at the ends of their supports
  assert float(s.w_kin(0.7 - 1e-4)) < 1e-3
  assert float(s.w_tw(0.3 + 1e-4)) < 1e-6
  r = np.asarray(progress(100))
  both = (np.asarray(s.w_kin(r)) > 0) & (np.asarray(s.w_tw(r)) > 0)
  assert r[both].min() > 0.3 and r[both].max() < 0.7  # overlap is (nu, rho)


def test_progress_design_choice_2():
  r = np.asarray(progress(100))
  assert r[0] == 0.0 and r[-1] == 1.0 and r[33] == pytest.approx(33 / 99)


@pytest.mark.parametrize("kwargs", [dict(rho=0.0), dict(nu=1.0), dict(w_kin_max=-1.0)])
def test_bad_schedule_rejected(kwargs):
  with pytest.raises(ValueError):
    PFGSchedule(**kwargs)


def test_step_weights_tabulate_the_schedule():
  s = PFGSchedule(w_kin_max=0.8, rho=0.35, w_tw_max=4.0, nu=0.6)
  w = step_weights(s, 7)
  assert w.num_steps == 7 and w.w_kin.dtype == np.float32
  r = np.arange(7) / 6
  np.testing.assert_allclose(w.w_kin, [np_w_kin(x, 0.8, 0.35) for x in r], atol=1e-6)
  np.testing.assert_allclose(w.w_tw, [np_w_tw(x, 4.0, 0.6) for x in r], atol=1e-6)
  assert step_weights(s, 1).w_kin.shape == (1,)


def test_step_weights_are_concrete_under_a_trace():
  seen = []
  jax.jit(lambda x: seen.append(step_weights(PFGSchedule(), 5)) or x)(0.0)
  (w,) = seen
  assert not isinstance(w.w_kin, jax.core.Tracer)
  np.testing.assert_allclose(w.w_kin, step_weights(PFGSchedule(), 5).w_kin)


def test_step_weights_check_shapes():
  w = step_weights(PFGSchedule(), 4)
  assert w.validate(4) is w
  with pytest.raises(ValueError, match="4 steps"):
    w.validate(5)
  with pytest.raises(ValueError, match=r"\(S,\)"):
    StepWeights(w_kin=jnp.zeros(4), w_tw=jnp.zeros(3)).validate()
  with pytest.raises(ValueError, match="num_steps"):
    step_weights(PFGSchedule(), 0)
