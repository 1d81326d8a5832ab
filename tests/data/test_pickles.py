"""Data pickles: the reader runs no code from the file and stands in for nuPlan classes; the
writer's pickles name only modules numpy 1 has."""

from __future__ import annotations

import pickle
import pickletools
import subprocess

import numpy as np
import pytest

from drivefuture_jax.data import logs, pickles
from drivefuture_jax.data.errors import LogFileError


def test_pickle_cannot_run_code(tmp_path):
  class Evil:
    def __reduce__(self):
      return (subprocess.call, (["touch", str(tmp_path / "pwned")],))

  path = tmp_path / "evil.pkl"
  path.write_bytes(pickle.dumps([Evil()]))
  with pytest.raises(LogFileError, match="refusing to load subprocess"):
    logs.load_log(path)
  assert not (tmp_path / "pwned").exists()

  class OpensFile:
    def __reduce__(self):
      return (np.memmap, (str(tmp_path / "made.bin"), np.uint8, "w+", 0, (8,)))

  path.write_bytes(pickle.dumps([OpensFile()]))
  with pytest.raises(LogFileError, match="refusing to load numpy"):
    logs.load_log(path)
  assert not (tmp_path / "made.bin").exists()


def test_nuplan_objects_become_opaque_stand_ins_and_missing_files_are_named(tmp_path):
  # A class of a module named nuplan.* pickled by reference; the reader never imports it.
  payload = (
    b"\x80\x03cnuplan.fake_tl\nTrafficLightStatusData\nq\x00)\x81q\x01}q\x02"
    b"(X\x06\x00\x00\x00statusq\x03K\x02X\x11\x00\x00\x00lane_connector_idq\x04K\x1fub."
  )
  path = tmp_path / "tl.pkl"
  path.write_bytes(payload)
  obj = pickles.load_pickle(path)
  assert isinstance(obj, pickles.OpaqueObject)
  assert (obj.module, obj.qualname) == ("nuplan.fake_tl", "TrafficLightStatusData")
  assert obj.attribute("status") == 2 and obj.attribute("lane_connector_id") == 31
  assert obj.attribute("absent", "default") == "default"
  with pytest.raises(LogFileError, match="synthetic scene file .*absent.pkl does not exist"):
    pickles.load_pickle(tmp_path / "absent.pkl", what="synthetic scene")


def test_numpy1_pickle_names_numpy_core_and_round_trips():
  obj = {"a": np.arange(3.0), "s": np.float32(2.5), "u": np.array(["car"], dtype="<U16")}
  data = pickles.numpy1_pickle(obj)
  names = [arg for op, arg, _ in pickletools.genops(data) if op.name == "GLOBAL"]
  assert any(n.startswith("numpy.core.multiarray ") for n in names), names
  assert not [n for n in names if n.startswith("numpy._core")], names
  back = pickle.loads(data)
  np.testing.assert_array_equal(back["a"], obj["a"])
  assert back["s"] == np.float32(2.5) and back["u"].dtype == obj["u"].dtype
