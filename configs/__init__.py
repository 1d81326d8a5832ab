"""Config files (`get_config()`), installed with the package as `drivefuture_jax.configs`."""
