"""The paper's table is the one source: configs/navtrain.py and the constructors' defaults agree."""

import dataclasses
import inspect

from drivefuture_jax import paper
from drivefuture_jax.data.features import FeatureSettings
from drivefuture_jax.data.stats import NAVTRAIN_STATS
from drivefuture_jax.diffusion.guidance import PFGSchedule
from drivefuture_jax.diffusion.sampler import SamplerConfig
from drivefuture_jax.diffusion.schedules import DDPMSchedule
from drivefuture_jax.models.drivefuture import DriveFuture
from drivefuture_jax.runs import build
from drivefuture_jax.runs.configs import load_config
from drivefuture_jax.training.loop import TrainSettings
from drivefuture_jax.training.loss import LossConfig
from drivefuture_jax.training.optimizer import OptimizerSettings
from tests.conftest import ROOT


def _defaults(cls) -> dict:
  return {
    f.name: f.default if f.default is not dataclasses.MISSING else f.default_factory()
    for f in dataclasses.fields(cls)
    if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
  }


def test_navtrain_config_builds_the_constructors_defaults():
  """Every object built from configs/navtrain.py equals the one its defaults give."""
  config = load_config(ROOT / "configs" / "navtrain.py")
  model_defaults = {
    name: p.default
    for name, p in inspect.signature(DriveFuture.__init__).parameters.items()
    if name not in ("self", "rngs")
  }
  kwargs = build.model_kwargs(config)
  kwargs.pop("dtype")  # the paper trains in bfloat16; the constructor's default is float32
  assert kwargs == {k: v for k, v in model_defaults.items() if k != "dtype"}
  assert build.feature_settings(config) == FeatureSettings()
  assert build.loss_config(config) == LossConfig()
  assert build.guidance_schedule(config) == PFGSchedule()
  assert build.diffusion_schedule(config) == DDPMSchedule()
  sampler = build.sampler_config(config)
  assert sampler.num_proposals == SamplerConfig().num_proposals == paper.NUM_PROPOSALS
  settings = build.train_settings(config)
  assert settings.latent_align_beta == _defaults(TrainSettings)["latent_align_beta"]
  assert settings.optimizer == OptimizerSettings(grad_accum=paper.GRAD_ACCUM)


def test_table_holds_the_papers_numbers():
  """A few numbers checked against the paper's text (Sec. 3-4, App. B)."""
  assert paper.NUM_PROPOSALS == 100 and paper.WM_QUERIES == 16 and paper.DIT_LAYERS == 5
  assert (paper.W_KIN_MAX, paper.RHO, paper.W_TW_MAX, paper.NU) == (1.5, 0.7, 2.5, 0.3)
  assert (paper.P_GT, paper.P_KIN, paper.P_NULL) == (0.4, 0.4, 0.2)
  assert paper.BATCH_SIZE * paper.NUM_DEVICES * paper.GRAD_ACCUM == 640
  assert NAVTRAIN_STATS.mean == paper.NAVTRAIN_TRAJ_MEAN
