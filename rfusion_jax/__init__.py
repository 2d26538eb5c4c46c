"""rfusion-jax: the pure math of RF-visual search (RFusion, SenSys 2021) in JAX.

This package imports nothing from `envs`, `agents` or `hardware`, and no module here does work
at import time.
"""

__version__ = "0.1.0"
