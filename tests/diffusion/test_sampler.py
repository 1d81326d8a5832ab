"""PFG sampler: batched equals per-scene, one compile for every schedule, the typed trace, the
branches as functions, steppers and branch switches."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.diffusion import sampler
from drivefuture_jax.diffusion.guidance import PFGSchedule, StepWeights, step_weights
from drivefuture_jax.diffusion.sampler import (
  DDIMStep,
  DDPMStep,
  SamplerConfig,
  SamplerTrace,
  branches_of,
  guided_noise,
  make_sample_fn,
  mean_trajectory,
  null_branch,
  null_kin_branch,
  pfg_combine,
  pfg_sample,
  scene_context,
  select_medoid,
  single_branch,
  stepper_from_name,
  tweedie_branch,
)
from drivefuture_jax.diffusion.schedules import DDPMSchedule
from drivefuture_jax.runs import build
from tests.conftest import random_batch, tiny_config


@pytest.fixture(scope="module")
def setup():
  config = tiny_config()
  model = build.build_model(config)
  # make the future pathway matter, as after training
  for i, blk in enumerate(model.planner.blocks):
    shape = blk.future_attn.out.kernel[...].shape
    blk.future_attn.out.kernel[...] = 0.3 * jax.random.normal(jax.random.key(i), shape)
  graphdef, params = nnx.split(model)
  batch = random_batch(config, 3)
  z_t, _ = jax.jit(lambda p: nnx.merge(graphdef, p).encode(batch.images, batch.status))(params)
  return config, graphdef, params, batch, z_t


def _sample(graphdef, params, z_t, motion, keys, sconf, weights=None):
  weights = step_weights(sconf.guidance, sconf.num_steps) if weights is None else weights
  fn = jax.jit(
    lambda p, z, m, k, w: pfg_sample(
      nnx.merge(graphdef, p), z, m, k, w, schedule=DDPMSchedule(), config=sconf
    )
  )
  return fn(params, z_t, motion, keys, weights)


def test_batched_equals_per_scene(setup):
  config, graphdef, params, batch, z_t = setup
  sconf = build.sampler_config(config)
  keys = jax.random.split(jax.random.key(7), 3)
  full = _sample(graphdef, params, z_t, batch.ego_motion, keys, sconf)
  assert full.proposals.shape == (3, 6, 8, 3) and full.selected.shape == (3, 8, 3)
  for i in range(3):
    one = _sample(
      graphdef, params, z_t[i : i + 1], batch.ego_motion[i : i + 1], keys[i : i + 1], sconf
    )
    chex.assert_trees_all_close(one.proposals[0], full.proposals[i], atol=2e-4, rtol=2e-4)
    chex.assert_trees_all_close(one.selected[0], full.selected[i], atol=2e-4, rtol=2e-4)


def test_one_compile_for_every_batch_and_schedule(setup, monkeypatch):
  config, graphdef, params, batch, _ = setup
  sconf = build.sampler_config(config)
  traces = []
  traced = sampler.pfg_sample
  monkeypatch.setattr(sampler, "pfg_sample", lambda *a, **k: traces.append(1) or traced(*a, **k))
  fn = make_sample_fn(graphdef, schedule=DDPMSchedule(), config=sconf)
  schedules = [None, PFGSchedule(w_kin_max=0.5, rho=0.4), PFGSchedule(w_kin_max=0.0, w_tw_max=0.0)]
  outs = []
  for seed, schedule in enumerate(schedules):
    other = random_batch(config, 3, seed=seed)
    weights = None if schedule is None else step_weights(schedule, sconf.num_steps)
    keys = jax.random.split(jax.random.key(seed), 3)
    outs.append(fn(params, other.images, other.status, other.ego_motion, keys, weights))
  assert len(traces) == 1
  assert not np.allclose(outs[0].proposals, outs[2].proposals, atol=1e-4)


def test_weights_argument_equals_the_configs_schedule(setup):
  config, graphdef, params, batch, z_t = setup
  keys = jax.random.split(jax.random.key(2), 3)
  schedule = PFGSchedule(w_kin_max=1.2, rho=0.6, w_tw_max=2.0, nu=0.2)
  base = build.sampler_config(config)
  by_config = dataclasses.replace(base, guidance=schedule)
  fn = jax.jit(
    chex.assert_max_traces(
      lambda p, z, m, k, w: pfg_sample(
        nnx.merge(graphdef, p), z, m, k, w, schedule=DDPMSchedule(), config=base
      ),
      n=1,
    )
  )
  swapped = fn(params, z_t, batch.ego_motion, keys, step_weights(schedule, base.num_steps))
  fn(params, z_t, batch.ego_motion, keys, step_weights(PFGSchedule(), base.num_steps))
  # weights=None tabulates the config's schedule: the same numbers
  reference = jax.jit(
    lambda p, z, m, k: pfg_sample(
      nnx.merge(graphdef, p), z, m, k, schedule=DDPMSchedule(), config=by_config
    )
  )(params, z_t, batch.ego_motion, keys)
  np.testing.assert_allclose(swapped.proposals, reference.proposals, atol=1e-5)


def test_weights_for_other_steps_rejected(setup):
  config, graphdef, params, batch, z_t = setup
  sconf = build.sampler_config(config)
  keys = jax.random.split(jax.random.key(0), 3)
  with pytest.raises(ValueError, match="step_weights"):
    _sample(graphdef, params, z_t, batch.ego_motion, keys, sconf, step_weights(PFGSchedule(), 4))


def test_trace_records_schedule_and_handover(setup):
  config, graphdef, params, batch, z_t = setup
  sconf = dataclasses.replace(build.sampler_config(config), trace=True)
  out = _sample(
    graphdef, params, z_t, batch.ego_motion, jax.random.split(jax.random.key(1), 3), sconf
  )
  assert isinstance(out.trace, SamplerTrace)
  s = sconf.num_steps
  assert out.trace.actions.shape == (s, 3, 6, 8, 4) and out.trace.x0.shape == (s, 3, 6, 8, 4)
  r = np.arange(s) / (s - 1)
  np.testing.assert_allclose(out.trace.w_kin, np.asarray(PFGSchedule().w_kin(r)), atol=1e-6)
  np.testing.assert_allclose(out.trace.w_tw, np.asarray(PFGSchedule().w_tw(r)), atol=1e-6)
  np.testing.assert_allclose(out.trace.actions[-1], out.actions, atol=1e-6)
  # the trace records the weights applied: none without PFG
  off = _sample(
    graphdef,
    params,
    z_t,
    batch.ego_motion,
    jax.random.split(jax.random.key(1), 3),
    dataclasses.replace(sconf, use_dspcfg=False),
  )
  np.testing.assert_array_equal(off.trace.w_kin, 0.0)
  np.testing.assert_array_equal(off.trace.w_tw, 0.0)


def test_branches_compose_the_guided_step(setup):
  """The functions a benchmark counts are the ones a step runs."""
  config, graphdef, params, batch, z_t = setup
  sconf = build.sampler_config(config)
  schedule = DDPMSchedule()
  a_s = jax.random.normal(jax.random.key(5), (3, 6, 8, 4))
  t = jnp.int32(40)
  pfg = branches_of(nnx.merge(graphdef, params), sconf)
  off = branches_of(nnx.merge(graphdef, params), dataclasses.replace(sconf, use_dspcfg=False))
  assert pfg.pfg and pfg.kinematic and pfg.future
  assert not off.pfg and off.kinematic

  @jax.jit
  def run(params, z_t, motion, a_s, t):
    model = nnx.merge(graphdef, params)
    ctx = scene_context(model, z_t, motion)
    e_s = model.planner.time_embedding(t)
    eps_null, eps_kin = null_kin_branch(model, ctx, a_s, e_s)
    eps_tw = tweedie_branch(model, ctx, a_s, e_s, eps_null, t, schedule=schedule)

    def guided(w_kin, w_tw, branches=pfg):
      w_kin, w_tw = jnp.float32(w_kin), jnp.float32(w_tw)
      return guided_noise(model, ctx, a_s, t, w_kin, w_tw, schedule=schedule, branches=branches)

    return dict(
      null=eps_null,
      kin=eps_kin,
      tw=eps_tw,
      null_alone=null_branch(model, ctx, a_s, e_s),
      single_kin=single_branch(model, ctx, a_s, e_s, kinematic=True),
      both=guided(0.7, 1.3),
      none=guided(0.0, 0.0),
      tw_only=guided(0.0, 2.0),
      off=guided(1.0, 1.0, off),
    )

  out = run(params, z_t, batch.ego_motion, a_s, t)
  np.testing.assert_allclose(out["null"], out["null_alone"], atol=1e-5)
  assert not np.allclose(out["kin"], out["null"], atol=1e-4)
  np.testing.assert_allclose(
    out["both"], pfg_combine(out["null"], out["kin"], out["tw"], 0.7, 1.3), atol=1e-5
  )
  np.testing.assert_allclose(out["none"], out["null"], atol=1e-5)
  np.testing.assert_allclose(
    out["tw_only"], pfg_combine(out["null"], out["null"], out["tw"], 0.0, 2.0), atol=1e-5
  )
  # without PFG one prediction, under Z_kin (kinematic source on) or Z_null
  np.testing.assert_allclose(out["single_kin"], out["kin"], atol=1e-5)
  np.testing.assert_allclose(out["off"], out["kin"], atol=1e-5)


def test_guidance_changes_proposals_and_switches_work(setup):
  config, graphdef, params, batch, z_t = setup
  keys = jax.random.split(jax.random.key(3), 3)
  base = build.sampler_config(config)
  pfg = _sample(graphdef, params, z_t, batch.ego_motion, keys, base)
  off = _sample(
    graphdef, params, z_t, batch.ego_motion, keys, dataclasses.replace(base, use_dspcfg=False)
  )
  no_kin = _sample(
    graphdef,
    params,
    z_t,
    batch.ego_motion,
    keys,
    dataclasses.replace(base, use_kinematic_extrap=False),
  )
  ddim = _sample(
    graphdef, params, z_t, batch.ego_motion, keys, dataclasses.replace(base, stepper=DDIMStep())
  )
  for out in (pfg, off, no_kin, ddim):
    assert np.all(np.isfinite(np.asarray(out.proposals)))
  assert not np.allclose(pfg.proposals, off.proposals, atol=1e-4)
  assert not np.allclose(pfg.proposals, no_kin.proposals, atol=1e-4)
  assert not np.allclose(pfg.proposals, ddim.proposals, atol=1e-4)
  # with both maxima at zero, PFG reduces to the null branch alone
  zero = step_weights(PFGSchedule(w_kin_max=0.0, w_tw_max=0.0), base.num_steps)
  null_only = _sample(graphdef, params, z_t, batch.ego_motion, keys, base, zero)
  off_null = _sample(
    graphdef,
    params,
    z_t,
    batch.ego_motion,
    keys,
    dataclasses.replace(base, use_dspcfg=False, use_kinematic_extrap=False),
  )
  np.testing.assert_allclose(null_only.proposals, off_null.proposals, rtol=1e-5, atol=1e-4)


def test_plain_ddpm_without_world_model():
  config = tiny_config(["model.use_wm=False"])
  model = build.build_model(config)
  graphdef, params = nnx.split(model)
  batch = random_batch(config, 2)
  sconf = build.sampler_config(config)
  branches = branches_of(model, sconf)
  assert not branches.future and not branches.pfg
  fn = make_sample_fn(graphdef, schedule=DDPMSchedule(), config=sconf)
  out = fn(
    params, batch.images, batch.status, batch.ego_motion, jax.random.split(jax.random.key(0), 2)
  )
  assert out.proposals.shape == (2, 6, 8, 3)
  z_t = jnp.zeros((2, 5, config.model.d_model))
  ctx = scene_context(model, z_t, batch.ego_motion)
  assert ctx.wm_kv is None and ctx.null_kin_kv is None
  e_s = model.planner.time_embedding(jnp.int32(3))
  with pytest.raises(ValueError, match="single_branch"):
    null_branch(model, ctx, jnp.zeros((2, 6, 8, 4)), e_s)


def test_medoid_selection():
  traj = jnp.zeros((1, 4, 8, 3)).at[0, :, :, 0].set(jnp.array([0.0, 1.0, 2.0, 10.0])[:, None])
  # mean x is 3.25: proposal 2 (x=2) is closest
  assert int(select_medoid(traj)[0]) == 2


def test_mean_selection_averages_poses_and_headings_on_the_circle():
  traj = np.zeros((1, 3, 8, 3))
  traj[0, :, :, 0] = np.array([1.0, 2.0, 6.0])[:, None]
  traj[0, :, :, 1] = np.array([0.0, 0.3, -0.6])[:, None]
  traj[0, :, :, 2] = np.array([np.pi - 0.1, -np.pi + 0.1, np.pi])[:, None]  # around +-pi
  got = np.asarray(mean_trajectory(jnp.asarray(traj)))
  np.testing.assert_allclose(got[0, :, 0], 3.0, rtol=1e-6)
  np.testing.assert_allclose(got[0, :, 1], -0.1, atol=1e-6)
  np.testing.assert_allclose(np.abs(got[0, :, 2]), np.pi, atol=1e-6)  # not the arithmetic ~1.05
  assert SamplerConfig(selection="mean").selection == "mean"
  with pytest.raises(ValueError, match="selection must be one of"):
    SamplerConfig(selection="scorer")


def test_steppers_are_values():
  schedule = DDPMSchedule()
  a, eps, noise = (jax.random.normal(jax.random.key(i), (1, 2, 8, 4)) for i in range(3))
  t, t_prev = jnp.int32(50), jnp.int32(40)
  np.testing.assert_array_equal(
    DDPMStep()(schedule, a, eps, t, t_prev, noise), schedule.ddpm_step(a, eps, t, t_prev, noise)
  )
  np.testing.assert_array_equal(
    DDIMStep(eta=0.5)(schedule, a, eps, t, t_prev, noise),
    schedule.ddim_step(a, eps, t, t_prev, noise, eta=0.5),
  )
  assert stepper_from_name("ddim") == DDIMStep() and stepper_from_name("ddpm") == DDPMStep()
  assert build.sampler_config(tiny_config(["sampler.method='ddim'"])).stepper == DDIMStep()


def test_bad_sampler_settings():
  with pytest.raises(ValueError, match="ddim"):
    stepper_from_name("euler")
  with pytest.raises(ValueError, match="eta"):
    DDIMStep(eta=2.0)
  with pytest.raises(ValueError, match="Stepper"):
    SamplerConfig(stepper="ddpm")
  with pytest.raises(ValueError, match="num_proposals"):
    SamplerConfig(num_proposals=0)


def test_outputs_are_pytrees():
  w = StepWeights(w_kin=jnp.zeros(3), w_tw=jnp.ones(3))
  assert len(jax.tree.leaves(w)) == 2
  trace = SamplerTrace(actions=jnp.zeros(1), x0=jnp.zeros(1), w_kin=w.w_kin, w_tw=w.w_tw)
  host = jax.tree.map(np.asarray, trace)
  assert isinstance(host, SamplerTrace) and isinstance(host.w_tw, np.ndarray)
