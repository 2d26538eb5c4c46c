"""Suite-wide set-up: one persistent XLA compilation cache per test session, so that a program
several tests (or a run and its resume) build again is compiled once."""

import tempfile

import jax

jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="rfusion-xla-cache-"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
