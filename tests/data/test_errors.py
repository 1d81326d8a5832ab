"""The data layer's error family: one base class, a ValueError, each failure its own type."""

from __future__ import annotations

import pytest

from drivefuture_jax.data import errors

LEAVES = (
  errors.DataRootError,
  errors.LogFileError,
  errors.FrameFormatError,
  errors.SensorFileError,
  errors.MapError,
  errors.RouteError,
  errors.SplitError,
  errors.SceneTokenError,
)


@pytest.mark.parametrize("error", LEAVES)
def test_every_error_is_a_navsim_data_error_and_a_value_error(error):
  assert issubclass(error, errors.NavsimDataError) and issubclass(error, ValueError)
  with pytest.raises(errors.NavsimDataError, match="the file x.pkl"):
    raise error("the file x.pkl")


def test_frame_errors_are_log_file_errors_and_the_others_are_apart():
  # A caller catching LogFileError also catches a bad frame inside the file, and nothing else.
  assert issubclass(errors.FrameFormatError, errors.LogFileError)
  others = [e for e in LEAVES if e not in (errors.LogFileError, errors.FrameFormatError)]
  for a in others:
    assert not issubclass(a, errors.LogFileError)
    assert [b for b in others if issubclass(a, b)] == [a]
  module_errors = {
    v for v in vars(errors).values() if isinstance(v, type) and issubclass(v, Exception)
  }
  assert module_errors == {errors.NavsimDataError, *LEAVES}
