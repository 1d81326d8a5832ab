"""The guidance-schedule notebook: committed without outputs, and runs top to bottom.

The run uses the demo config, freshly initialised (the workdir given has no checkpoint), on a
small world the notebook generates into an empty folder, with 2 scenes, 3 proposals and 6 steps.
"""

import os
import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

pytestmark = pytest.mark.slow

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "guidance_schedules.ipynb"


def test_committed_notebook_has_no_outputs():
  nb = nbformat.read(NOTEBOOK, as_version=4)
  nbformat.validate(nb)
  code = [c for c in nb.cells if c.cell_type == "code"]
  assert code
  for cell in code:
    assert cell.outputs == [], cell.source[:60]
    assert cell.execution_count is None, cell.source[:60]


def _texts(nb) -> str:
  out = []
  for cell in nb.cells:
    for o in cell.get("outputs", []):
      if o.output_type == "stream":
        out.append(o.text)
      elif "data" in o:
        out.append(o["data"].get("text/plain", ""))
  return "\n".join(out)


@pytest.fixture
def notebook_env(tmp_path, monkeypatch):
  world = tmp_path / "world"
  world.mkdir()
  env = {
    "DRIVEFUTURE_WORLD": str(world),
    "DRIVEFUTURE_WORKDIR": str(tmp_path / "no_run"),
    "DRIVEFUTURE_CONFIG": "configs/demo.py",
    "DRIVEFUTURE_NUM_SCENES": "2",
    "DRIVEFUTURE_NUM_PROPOSALS": "3",
    "DRIVEFUTURE_NUM_STEPS": "6",
    "JAX_PLATFORMS": "cpu",
    "JAX_COMPILATION_CACHE_DIR": str(ROOT / ".jax_cache"),
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5",
  }
  for key, value in env.items():
    monkeypatch.setenv(key, value)
  monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
  return world


def test_notebook_executes(notebook_env):
  nb = nbformat.read(NOTEBOOK, as_version=4)
  client = NotebookClient(
    nb,
    timeout=300,
    kernel_name="python3",
    resources={"metadata": {"path": str(NOTEBOOK.parent)}},
  )
  client.execute()
  text = _texts(nb)
  assert "freshly initialised configs/demo.py" in text
  assert "P = 3 proposals per scene, S = 6 denoising steps" in text
  for setting in ("default PFG", "guidance off", "kinematic only", "Tweedie only", "rho=0.9"):
    assert setting in text, setting
  images = sum(
    1 for c in nb.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})
  )
  # schedule, 4 sweeps, camera + BEV, 2 setting grids, 4 sweep grids, 2 traces, 3 final figures
  assert images == 1 + 4 + 2 + 2 + 4 + 2 + 3
  assert (notebook_env / "openscene").is_dir()
