"""The data layer's errors: every failure on bad input is a `NavsimDataError` (a `ValueError`)
that names the file or token and says what to do."""

from __future__ import annotations

# ---------------------------------------------------------------------------------------------
# Errors


class NavsimDataError(ValueError):
  """Base class of every data-layer error: bad or missing NAVSIM/OpenScene/nuPlan input."""


class DataRootError(NavsimDataError):
  """An environment variable is unset or points at a folder that does not exist."""


class LogFileError(NavsimDataError):
  """A log or scene pickle is missing, truncated or not in the OpenScene format."""


class FrameFormatError(LogFileError):
  """A frame dict lacks a key NAVSIM reads, or a value has the wrong type or shape."""


class SensorFileError(NavsimDataError):
  """A camera image or LiDAR file is absent or cannot be decoded."""


class MapError(NavsimDataError):
  """A nuPlan map is not installed, is corrupt, or lacks a layer or column."""


class RouteError(NavsimDataError):
  """A scene has no route, or a route id is not a roadblock of its map."""


class SplitError(NavsimDataError):
  """A split name or split file cannot be resolved or is malformed."""


class SceneTokenError(NavsimDataError):
  """A token was asked for that the loaded split does not hold."""
