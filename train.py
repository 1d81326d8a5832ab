"""Train DriveFuture: `python train.py --config configs/navtrain.py --workdir runs/navtrain`.

Any config value can be overridden: `--config.train.batch_size=32`; a named variant is
`--config configs/demo.py:tiny`. Configs are locked: an override of a field that does not exist
is an error. An existing workdir resumes from its latest checkpoint; SIGTERM/SIGINT save a
checkpoint before stopping.

A config with a `scorer` section (configs/scorer_demo.py, configs/scorer_navtrain.py) trains the
GTRS-Dense trajectory scorer instead (`drivefuture_jax.runs.scorer_training`): vocabularies,
targets, then the scorer; a finished scorer workdir is not trained again, an interrupted one
resumes from its last epoch's checkpoint.
"""

import sys

from absl import app, flags, logging
from ml_collections import config_flags

from drivefuture_jax.data.errors import NavsimDataError
from drivefuture_jax.runs.scorer_training import is_scorer_config, train_scorer_run
from drivefuture_jax.runs.training import train
from drivefuture_jax.training.checkpointing import CheckpointError
from drivefuture_jax.training.compile_cache import enable_compilation_cache

_CONFIG = config_flags.DEFINE_config_file(
  "config", None, "config file (get_config()), optionally file.py:variant", lock_config=True
)
_WORKDIR = flags.DEFINE_string("workdir", None, "run directory (checkpoints, logs, config)")
_MAX_STEPS = flags.DEFINE_integer("max_steps", None, "stop after this many steps (default: epochs)")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)  # orbax reports every save at INFO
  enable_compilation_cache()
  if is_scorer_config(_CONFIG.value):
    try:
      result = train_scorer_run(_CONFIG.value, _WORKDIR.value, max_steps=_MAX_STEPS.value)
    except (NavsimDataError, CheckpointError) as e:
      sys.exit(f"error: {e}")
    how = "trained" if result.trained else "already trained"
    print(f"scorer {how} to step {result.step}; checkpoints in {result.workdir / 'checkpoints'}")
    return
  result = train(_CONFIG.value, _WORKDIR.value, max_steps=_MAX_STEPS.value)
  how = "stopped by signal" if result.stopped_by_signal else "finished"
  print(f"training {how} at step {result.step}; checkpoints in {result.workdir / 'checkpoints'}")


if __name__ == "__main__":
  app.run(main)
