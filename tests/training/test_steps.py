"""The jitted training step on a tiny DriveFuture: pure, counts steps, folds the step into the
key, lowers the loss on a fixed batch, EMA and LatentAlign alpha(e) by their formulas, gradient
accumulation equals one step on the joined batch, no recompiles."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.diffusion.schedules import DDPMSchedule
from drivefuture_jax.models.drivefuture import DriveFuture
from drivefuture_jax.training.loss import LossConfig
from drivefuture_jax.training.optimizer import OptimizerSettings, make_optimizer
from drivefuture_jax.training.state import TrainState
from drivefuture_jax.training.steps import StepConfig, make_train_step
from tests.numpy_params import numpy_params

HORIZON, IMG, BEV_SIZE, CLASSES = 4, 32, (4, 4), 3
MODEL_KWARGS = dict(
  backbone="tiny",
  backbone_width=4,
  num_frames=2,
  num_views=2,
  anchor_grid=(1, 1),
  bev_grid=(2, 2),
  bev_layers=1,
  d_model=16,
  num_heads=2,
  ffn_dim=32,
  status_dim=8,
  bev_classes=CLASSES,
  bev_size=BEV_SIZE,
  horizon=HORIZON,
  wm_queries=2,
  wm_layers=1,
  wm_ffn_dim=32,
  dit_layers=1,
  dit_heads=2,
)
STEPS_PER_EPOCH, TOTAL_EPOCHS, EMA_DECAY, WARMUP = 2, 4.0, 0.9, 4
# Compiling the whole model's backward pass dominates this module on CPU; XLA's backend
# optimisation level changes how fast the step runs, not what it computes.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def _model(seed=0, **overrides):
  """Tiny DriveFuture with parameters drawn in numpy (`tests.numpy_params`): norm scales one,
  biases zero, everything else N(0, 0.02^2)."""
  make = lambda: DriveFuture(**MODEL_KWARGS, **overrides, rngs=nnx.Rngs(0))
  return numpy_params(make, seed=seed, scale_noise=0.0, other=0.02, named={"bias": 0.0})


def _batch(b, seed=0):
  """A training batch of random inputs and plausible targets, as the input pipeline gives it."""
  rng = np.random.default_rng(seed)
  speed = rng.uniform(1, 8, (b, 1))
  steps = 0.5 * np.arange(1, HORIZON + 1)[None, :]
  traj = np.stack([speed * steps, rng.normal(0, 0.3, (b, HORIZON)), np.zeros((b, HORIZON))], -1)
  u8 = lambda *shape: jnp.asarray(rng.integers(0, 256, shape), jnp.uint8)
  return {
    "images": u8(b, 2, 2, IMG, IMG, 3),
    "status": jnp.asarray(rng.normal(size=(b, 8)), jnp.float32),
    "ego_motion": jnp.asarray(
      np.concatenate([speed, np.zeros_like(speed), rng.normal(0, 0.5, (b, 2))], -1), jnp.float32
    ),
    "trajectory": jnp.asarray(traj, jnp.float32),
    "bev_labels": jnp.asarray(rng.integers(0, CLASSES, (b, *BEV_SIZE)), jnp.int32),
    "future_images": u8(b, 2, IMG, IMG, 3),
    "has_future": jnp.asarray([True, False] * (b // 2) + [True] * (b % 2)),
    "token": np.arange(b),  # pipeline extras that are not Batch fields are ignored
  }


def _step_fn(graphdef, *, loss_cfg=None, grad_accum=1, ema_decay=0.0, **opt_kwargs):
  optimizer, lr_schedule = make_optimizer(OptimizerSettings(grad_accum=grad_accum, **opt_kwargs))
  step = make_train_step(
    graphdef,
    optimizer=optimizer,
    lr_schedule=lr_schedule,
    schedule=DDPMSchedule(num_train_timesteps=20),
    loss_cfg=loss_cfg or LossConfig(),
    step_cfg=StepConfig(
      steps_per_epoch=STEPS_PER_EPOCH,
      total_epochs=TOTAL_EPOCHS,
      ema_decay=ema_decay,
      grad_accum=grad_accum,
    ),
  )
  return optimizer, lr_schedule, step


@pytest.fixture(scope="module")
def setup():
  """One compiled step (Adam, warmup, EMA), guarded against retracing, for all tests below."""
  graphdef, params = _model()
  optimizer, lr_schedule, step = _step_fn(
    graphdef, learning_rate=3e-3, grad_clip=1.0, warmup_steps=WARMUP, ema_decay=EMA_DECAY
  )
  jitted = jax.jit(chex.assert_max_traces(step, n=1), compiler_options=FAST_COMPILE)
  state = TrainState.create(params, optimizer, seed=0, ema=True)
  return jitted, lr_schedule, state, _batch(2)


def test_step_is_pure_and_counts_steps(setup):
  step, _, state, batch = setup
  s1, m1 = step(state, batch)
  s1b, m1b = step(state, batch)
  chex.assert_trees_all_equal((s1, m1), (s1b, m1b))
  assert int(state.step) == 0 and int(s1.step) == 1
  s2, _ = step(s1, batch)
  assert int(s2.step) == 2
  assert set(m1) >= {"loss", "plan", "bev", "alpha", "grad_norm", "lr", "epoch"}
  assert all(np.isfinite(float(v)) for v in m1.values())
  assert float(m1["grad_norm"]) > 0
  # warmup: the first update has learning rate 0; the second moves every parameter leaf that
  # the loss reaches
  chex.assert_trees_all_equal(s1.params, state.params)
  moved = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), s2.params, state.params)
  assert sum(jax.tree.leaves(moved)) > 0.9 * len(jax.tree.leaves(moved))
  np.testing.assert_allclose(
    float(m1["loss"]), 10.0 * float(m1["plan"]) + 10.0 * float(m1["bev"]), rtol=1e-6
  )


def test_randomness_is_the_step_folded_into_the_key(setup):
  """Same params at another step counter draw other timesteps and noise (plan loss changes); the
  BEV loss does not use the key; the same counter reproduces the numbers (exact resume)."""
  step, _, state, batch = setup
  _, m0 = step(state, batch)
  _, m5 = step(state.replace(step=jnp.asarray(5, jnp.int32)), batch)
  _, m5b = step(state.replace(step=jnp.asarray(5, jnp.int32)), batch)
  assert float(m0["plan"]) != float(m5["plan"])
  assert float(m0["bev"]) == float(m5["bev"])
  chex.assert_trees_all_equal(m5, m5b)
  _, m_rng = step(state.replace(rng=jax.random.PRNGKey(1)), batch)
  assert float(m0["plan"]) != float(m_rng["plan"])


def test_loss_decreases_on_a_fixed_batch(setup):
  """Eight steps on one batch; the loss before and after is read at the same step counter (so at
  the same sources, timesteps and noise)."""
  step, _, state, batch = setup
  _, before = step(state, batch)
  s = state
  for _ in range(8):
    s, _ = step(s, batch)
  _, after = step(s.replace(step=state.step), batch)
  assert float(after["loss"]) < 0.9 * float(before["loss"])
  assert float(after["bev"]) < float(before["bev"])
  assert float(after["plan"]) < float(before["plan"])


def test_metrics_follow_latent_align_and_the_learning_rate_schedule(setup):
  """alpha(e) = 1 - sigmoid(beta (e - e0 E)) at e = step / steps_per_epoch; lr is the linear
  warmup at the optimizer update count; EMA = d EMA + (1 - d) params."""
  step, _, state, batch = setup
  s = state
  for k in range(3):
    new, m = step(s, batch)
    e = k / STEPS_PER_EPOCH
    alpha = 1.0 - 1.0 / (1.0 + math.exp(-0.25 * (e - 0.83 * TOTAL_EPOCHS)))
    assert float(m["epoch"]) == pytest.approx(e)
    assert float(m["alpha"]) == pytest.approx(alpha, rel=1e-5)
    assert float(m["lr"]) == pytest.approx(3e-3 * k / WARMUP, abs=1e-9)
    ema_ref = jax.tree.map(
      lambda e_, p: EMA_DECAY * np.asarray(e_) + (1 - EMA_DECAY) * np.asarray(p),
      s.ema_params,
      new.params,
    )
    chex.assert_trees_all_close(new.ema_params, ema_ref, rtol=1e-6, atol=1e-7)
    s = new


def test_gradient_accumulation_equals_one_step_on_the_joined_batch():
  """k = 2 micro-batches through optax.MultiSteps average their gradients into one update.

  Micro-batches [x0, x0] then [x1, x1] have the mean gradient of the joined batch [x0, x1], so
  they must give the parameters that [x0, x1] twice gives, and that update must be one SGD step
  along the joined batch's gradient (norm: the step's grad_norm metric); the EMA moves once, with
  that update, not on the accumulating micro-step. One compiled program,
  since every micro-batch has the same shape. The BEV loss alone is used: unlike the sampled
  diffusion timesteps and noise it does not depend on the step's key.
  """
  lr = 0.5
  # without the world model: its branch only feeds the plan loss, which is off here
  graphdef, params = _model(seed=1, use_wm=False)
  optimizer, _, step = _step_fn(
    graphdef,
    loss_cfg=LossConfig(lambda_plan=0.0),
    grad_accum=2,
    ema_decay=0.5,
    name="sgd",
    learning_rate=lr,
    grad_clip=0.0,
  )
  step = jax.jit(step, compiler_options=FAST_COMPILE)
  batch = _batch(2, seed=2)
  take = lambda rows: jax.tree.map(lambda x: x[np.asarray(rows)], batch)
  start = TrainState.create(params, optimizer, seed=0, ema=True)

  s, m_first = step(start, take([0, 0]))
  chex.assert_trees_all_equal(s.params, params)  # accumulating: no update yet
  chex.assert_trees_all_equal(s.ema_params, params)  # EMA moves once per optimizer update
  assert int(s.step) == 1
  split, _ = step(s, take([1, 1]))
  assert int(split.step) == 2
  ema_ref = jax.tree.map(lambda e, p: 0.5 * e + 0.5 * p, params, split.params)
  chex.assert_trees_all_close(split.ema_params, ema_ref, rtol=1e-6, atol=1e-7)
  third, _ = step(split, take([0, 0]))  # accumulating again: parameters and EMA stand still
  chex.assert_trees_all_equal(third.params, split.params)
  chex.assert_trees_all_equal(third.ema_params, split.ema_params)

  s, m_joined = step(start, batch)
  joined, _ = step(s, batch)
  chex.assert_trees_all_close(split.params, joined.params, rtol=1e-4, atol=1e-6)

  delta = jax.tree.map(
    lambda a, b: np.asarray(a, np.float64) - np.asarray(b), joined.params, params
  )
  norm = math.sqrt(sum(float((d**2).sum()) for d in jax.tree.leaves(delta)))
  assert norm == pytest.approx(lr * float(m_joined["grad_norm"]), rel=1e-4)
  assert float(m_first["lr"]) == lr
