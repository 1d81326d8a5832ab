"""Tests of the PDM scorer (drivefuture_jax.metrics.pdm), one module each."""
