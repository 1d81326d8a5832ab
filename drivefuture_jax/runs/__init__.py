"""Runs: the only layer that reads configs (`ml_collections.ConfigDict`) and orchestrates.

Everything below it (models, diffusion, data, metrics, training, viz) takes explicit, typed,
frozen arguments. `runs.build` turns a config into those objects; `runs.training`,
`runs.evaluation`, `runs.explore` and `runs.demo` are what train.py, evaluate.py, the notebook
and the demo call.
"""
