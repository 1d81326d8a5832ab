"""Tests of the synthetic world (drivefuture_jax.data.synthetic), one module each."""
