"""bench/sampler.py's FLOP count: the sampler's own branches, for every branch configuration."""

import importlib.util

import jax
import pytest
from flax import nnx

from drivefuture_jax.diffusion.guidance import PFGSchedule, step_weights
from drivefuture_jax.diffusion.schedules import DDPMSchedule
from drivefuture_jax.runs import build
from tests.conftest import ROOT, tiny_config


@pytest.fixture(scope="module")
def bench():
  spec = importlib.util.spec_from_file_location("bench_sampler", ROOT / "bench" / "sampler.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def _count(bench, overrides, weights=None):
  config = tiny_config(overrides)
  graphdef, params = nnx.split(build.build_model(config))
  m = config.model
  z_t = jax.random.normal(jax.random.key(0), (2, m.bev_grid[0] * m.bev_grid[1] + 1, m.d_model))
  motion = jax.numpy.tile(jax.numpy.array([[8.0, 0.0, 0.3, 0.0]]), (2, 1))
  sconf = build.sampler_config(config)
  return sconf, bench.count_flops(
    graphdef, params, z_t, motion, sconf, schedule=DDPMSchedule(), weights=weights
  )


def test_pfg_count_adds_up_the_steps(bench):
  sconf, c = _count(bench, [])
  f, k = c["per_step"], c["kinds"]
  assert sum(k.values()) == sconf.num_steps
  assert k["null+kin"] and k["null+kin+tweedie"] and k["null+tweedie"]
  assert f["tweedie"] > f["null+kin"] > f["null"] > 0 and c["invariant"] > 0
  steps = (
    k["null+kin"] * f["null+kin"]
    + k["null+kin+tweedie"] * (f["null+kin"] + f["tweedie"])
    + k["null+tweedie"] * (f["null"] + f["tweedie"])
    + k["null"] * f["null"]
  )
  assert c["total"] == pytest.approx(c["invariant"] + sconf.num_steps * c["embedding"] + steps)
  # guidance off by weights: null-only steps
  zero = step_weights(PFGSchedule(w_kin_max=0.0, w_tw_max=0.0), sconf.num_steps)
  _, off = _count(bench, [], zero)
  assert off["kinds"]["null"] == sconf.num_steps
  assert off["total"] < c["total"]


@pytest.mark.parametrize(
  "overrides",
  [
    # the single-branch bench run without --skip-single-branch's own override
    ["model.use_wm=False", "sampler.use_dspcfg=False"],
    ["model.use_wm=False"],
    ["sampler.use_dspcfg=False"],
  ],
)
def test_single_branch_count(bench, overrides):
  sconf, c = _count(bench, overrides)
  assert c["kinds"] == {"single": sconf.num_steps}
  assert set(c["per_step"]) == {"single"} and c["per_step"]["single"] > 0
  assert c["total"] == pytest.approx(
    c["invariant"] + sconf.num_steps * (c["embedding"] + c["per_step"]["single"])
  )


def test_count_without_kinematic_source(bench):
  sconf, c = _count(bench, ["sampler.use_kinematic_extrap=False"])
  assert "null+kin" not in c["per_step"]
  assert c["kinds"]["null+kin"] == c["kinds"]["null+kin+tweedie"] == 0
  assert c["kinds"]["null"] + c["kinds"]["null+tweedie"] == sconf.num_steps
