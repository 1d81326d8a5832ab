"""Tests of the metrics layer: intervals and submissions here, the PDM scorer in pdm/."""
