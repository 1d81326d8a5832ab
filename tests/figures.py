"""Helpers of the figure tests (tests/viz, tests/runs/test_explore.py): a world, PNG, curves."""

import io

from matplotlib.figure import Figure

from drivefuture_jax.data.features import FeatureSettings
from drivefuture_jax.runs import explore
from tests.data.conftest_features import make_world, world_paths

SETTINGS = FeatureSettings(
  image_size=(32, 128), bev_size=(16, 32), bev_pixel_size=2.0, num_agents=6, jpeg_quality=90
)


def viz_world(tmp_path_factory):
  """(paths, loader, two moving scenes) of a small synthetic world."""
  root = make_world(tmp_path_factory, "viz_world", seed=5)
  paths = world_paths(root)
  _, loader = explore.open_split("synthetic_test", paths)
  return paths, loader, explore.pick_scenes(loader, 2, min_speed=1.0)


def render(fig: Figure) -> bytes:
  """The figure as PNG bytes (draws every artist, so a broken one fails here)."""
  buf = io.BytesIO()
  fig.savefig(buf, format="png", dpi=40)
  assert buf.getvalue()[:4] == b"\x89PNG"
  return buf.getvalue()


def line(ax, gid):
  """The one line of `ax` with this gid."""
  lines = [x for x in ax.get_lines() if x.get_gid() == gid]
  assert len(lines) == 1, (gid, [x.get_gid() for x in ax.get_lines()])
  return lines[0]
