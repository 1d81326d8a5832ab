"""evaluate.py's choice of selection: --scorer, or sampler.selection='scorer' with its run."""

import argparse
import pathlib
import sys

import pytest

from tests.conftest import ROOT, tiny_config

sys.path.insert(0, str(ROOT))
import evaluate  # noqa: E402


def _args(**kw):
  base = dict(scorer=None, scorer_candidates=None, baseline=None)
  return argparse.Namespace(**{**base, **kw})


def test_the_config_names_the_scorer_run():
  config = tiny_config(
    ["sampler.selection='scorer'", "sampler.scorer_run='/runs/s'", "sampler.scorer_candidates=''"]
  )
  assert evaluate._scorer_of(_args(), config) == (pathlib.Path("/runs/s"), None)
  config = tiny_config(["sampler.selection='scorer'", "sampler.scorer_run='/runs/s'"])
  got = evaluate._scorer_of(_args(scorer_candidates="proposals+vocab"), config)
  assert got == (pathlib.Path("/runs/s"), "proposals+vocab")
  # --scorer wins; the medoid needs nothing
  assert evaluate._scorer_of(_args(scorer=pathlib.Path("/x")), config)[0] == pathlib.Path("/x")
  assert evaluate._scorer_of(_args(), tiny_config()) == (None, None)


def test_selection_scorer_without_a_run_names_the_fix():
  with pytest.raises(ValueError, match="sampler.scorer_run=RUN"):
    evaluate._scorer_of(_args(), tiny_config(["sampler.selection='scorer'"]))
  with pytest.raises(ValueError, match="not a baseline"):
    evaluate._scorer_of(_args(baseline="human"), tiny_config(["sampler.selection='scorer'"]))
