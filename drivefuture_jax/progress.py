"""Progress bars that suit where the output goes.

On a terminal (or in a notebook) `progress_bar` is tqdm's live bar. Written to a file or a pipe, a
live bar is hundreds of carriage-return redraws per minute in the log; there it prints one plain
line every `percent_step` percent of the work instead (and one at the end), with the rate, the
elapsed time and the latest postfix values.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import IO, Any

from tqdm.auto import tqdm


def _in_notebook() -> bool:
  """Running inside a Jupyter kernel (not merely with ipykernel imported)."""
  ipython = sys.modules.get("IPython")
  shell = getattr(ipython, "get_ipython", lambda: None)() if ipython else None
  return type(shell).__name__ == "ZMQInteractiveShell"


def _interactive(file: IO) -> bool:
  if _in_notebook():  # tqdm.auto draws a widget there
    return True
  isatty = getattr(file, "isatty", None)
  return bool(isatty and isatty())


def progress_bar(
  iterable: Iterable | None = None,
  *,
  total: int | None = None,
  desc: str = "",
  unit: str = "it",
  initial: int = 0,
  disable: bool = False,
  file: IO | None = None,
  percent_step: float = 5.0,
):
  """A progress bar over `iterable` or `total` units (tqdm's `update`/`set_postfix`/`close`).

  Args:
    iterable: items to iterate over (its length is the total when it has one), or None.
    total: units of work; default len(iterable).
    desc: label; unit: name of one unit of work.
    initial: units already done (a resumed run).
    disable: no output at all.
    file: where to write (default stderr).
    percent_step: in a log file, print a line each time this many percent more are done.

  Returns:
    A tqdm bar on a terminal or in a notebook, else a `LineProgress`.
  """
  file = sys.stderr if file is None else file
  if total is None and iterable is not None and hasattr(iterable, "__len__"):
    total = len(iterable)
  if disable or _interactive(file):
    return tqdm(
      iterable,
      total=total,
      desc=desc,
      unit=unit,
      initial=initial,
      disable=disable,
      file=file,
      dynamic_ncols=True,
    )
  return LineProgress(
    iterable, total=total, desc=desc, unit=unit, initial=initial, file=file, step=percent_step
  )


class LineProgress:
  """Plain-line progress for logs: a line per `step` percent, one at the end (see the module)."""

  def __init__(self, iterable, *, total, desc, unit, initial, file, step):
    if step <= 0:
      raise ValueError(f"percent_step must be > 0, got {step}")
    self.iterable = iterable
    self.total = total
    self.desc = desc
    self.unit = unit
    self.n = initial
    self.file = file
    self.step = step
    self.postfix: dict[str, Any] = {}
    self._start_n = initial
    self._start = time.perf_counter()
    self._next = self._threshold(initial)
    self._closed = False

  def _threshold(self, n: int) -> float:
    """The next count at which a line is due (every step percent; unknown totals: powers of 2)."""
    if not self.total:
      return max(1, 2 ** int(n).bit_length())
    done = 100.0 * n / self.total
    return (int(done // self.step) + 1) * self.step * self.total / 100.0

  def _line(self) -> str:
    elapsed = time.perf_counter() - self._start
    rate = (self.n - self._start_n) / elapsed if elapsed > 0 else 0.0
    head = f"{self.desc}: " if self.desc else ""
    if self.total:
      head += f"{100.0 * self.n / self.total:3.0f}% {self.n}/{self.total}"
    else:
      head += f"{self.n}"
    post = "".join(f" {k}={v}" for k, v in self.postfix.items())
    return f"{head} {self.unit} [{elapsed:.0f} s, {rate:.3g} {self.unit}/s]{post}"

  def update(self, n: int = 1) -> None:
    self.n += n
    if self.n >= self._next:
      print(self._line(), file=self.file, flush=True)
      self._next = self._threshold(self.n)

  def set_postfix(self, **values) -> None:
    self.postfix = dict(values)

  def write(self, text: str) -> None:
    """A message line between progress lines (as `tqdm.write` puts one above a live bar)."""
    print(text, file=self.file, flush=True)

  def close(self) -> None:
    if self._closed:
      return
    self._closed = True
    if not self.total or self.n < self.total:  # a full bar printed its 100% line already
      print(self._line(), file=self.file, flush=True)

  def __iter__(self) -> Iterator:
    try:
      for item in self.iterable:
        yield item
        self.update(1)
    finally:
      self.close()

  def __enter__(self) -> LineProgress:
    return self

  def __exit__(self, *exc) -> None:
    self.close()
