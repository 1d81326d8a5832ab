"""The synthetic world the generator, traffic, world, lidar and writer tests read (conftest.py's
`world_root`): its size, its logs and box polygons to check footprints with."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
from shapely.geometry import Polygon

SIZE = (160, 90)
FRAMES = 20


def read_logs(root: Path) -> dict[str, list[dict]]:
  """Log name -> its frame dicts, for every log of the world at `root`."""
  return {
    p.stem: pickle.loads(p.read_bytes())
    for p in sorted((root / "openscene" / "navsim_logs").glob("*/*.pkl"))
  }


def box_polygon(x, y, length, width, yaw) -> Polygon:
  """The box centred at (x, y) with heading `yaw`."""
  c, s = np.cos(yaw), np.sin(yaw)
  corners = [(length / 2, width / 2), (-length / 2, width / 2), (-length / 2, -width / 2)]
  corners.append((length / 2, -width / 2))
  return Polygon([(x + c * dx - s * dy, y + s * dx + c * dy) for dx, dy in corners])
