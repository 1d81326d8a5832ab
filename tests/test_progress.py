"""Progress bars: live on a terminal, a plain line every few percent in a log file."""

import io
import sys
import types

import pytest
from tqdm.auto import tqdm

from drivefuture_jax.progress import LineProgress, progress_bar


class _Terminal(io.StringIO):
  def isatty(self):
    return True


def test_a_log_file_gets_a_line_every_few_percent_and_no_redraws():
  out = io.StringIO()
  bar = progress_bar(total=1000, desc="train", unit="step", file=out, percent_step=10)
  assert isinstance(bar, LineProgress)
  for i in range(1000):
    bar.update(1)
    bar.set_postfix(loss=f"{1.0 / (i + 1):.3f}")
  bar.close()
  lines = out.getvalue().splitlines()
  assert "\r" not in out.getvalue()
  assert len(lines) == 10  # 10%, 20%, ..., 100%; close adds nothing to a full bar
  assert lines[0].startswith("train:  10% 100/1000 step") and lines[-1].startswith("train: 100%")
  assert "loss=" in lines[-1] and "step/s" in lines[-1]


def test_iterating_a_log_bar_and_stopping_early_says_where():
  out = io.StringIO()
  for i in progress_bar(range(50), desc="planning", file=out, percent_step=50):
    if i == 30:
      break
  lines = out.getvalue().splitlines()
  assert [line.split()[1] for line in lines] == ["50%", "60%"]  # 25/50 printed, then stopped at 30


def test_a_resumed_run_counts_from_where_it_was_and_unknown_totals_double():
  out = io.StringIO()
  bar = progress_bar(total=100, initial=40, file=out, percent_step=25)
  bar.update(10)
  assert out.getvalue().split()[0] == "50%"
  out = io.StringIO()
  bar = progress_bar(file=out)
  for _ in range(10):
    bar.update(1)
  bar.close()
  assert [line.split()[0] for line in out.getvalue().splitlines()] == ["1", "2", "4", "8", "10"]


def test_an_imported_ipykernel_is_not_a_notebook(monkeypatch):
  # Tools such as nbclient import ipykernel without running in a kernel.
  monkeypatch.setitem(sys.modules, "ipykernel", types.ModuleType("ipykernel"))
  assert isinstance(progress_bar(total=3, file=io.StringIO()), LineProgress)


def test_a_terminal_gets_the_live_bar_and_disable_is_silent():
  assert isinstance(progress_bar(total=3, file=_Terminal()), tqdm)
  out = io.StringIO()
  bar = progress_bar(total=3, file=out, disable=True)
  bar.update(3)
  bar.close()
  assert out.getvalue() == ""
  with pytest.raises(ValueError, match="percent_step"):
    progress_bar(total=3, file=io.StringIO(), percent_step=0)
