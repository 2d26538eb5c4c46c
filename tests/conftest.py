"""Suite-wide set-up: one persistent XLA compilation cache per test process, so that a program
several tests (or a run and its resume) build again is compiled once; removed at exit."""

import atexit
import shutil
import tempfile

import jax

_CACHE = tempfile.mkdtemp(prefix="rfusion-xla-cache-")
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.25)
