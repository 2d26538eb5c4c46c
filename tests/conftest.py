"""Suite-wide set-up.

- XLA compiles for speed of compiling, not of running: the suite's programs are small and
  compile-bound on a CPU (LLVM at -O0, no expensive passes, the classic loop emitters halve the
  compile of `SearchEnv.step`; running it is 2-3x slower, which only the soak notices, so the
  soak runs in a process of its own with XLA's defaults). Set before JAX starts its backend;
  subprocesses inherit it.
- One persistent XLA compilation cache per test process, so that a program several tests (or a
  run and its resume) build again is compiled once; removed at exit.
"""

import atexit
import os
import shutil
import tempfile

FAST_COMPILE = ("--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true "
                "--xla_cpu_use_fusion_emitters=false")
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE}".strip()

import jax  # noqa: E402  (after XLA_FLAGS)

_CACHE = tempfile.mkdtemp(prefix="rfusion-xla-cache-")
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.25)


# Test files by their measured time on 2 cores, the longest first. `--dist loadfile` hands files
# to the workers in collection order (`--no-loadscope-reorder`; xdist would otherwise sort them by
# their number of tests), so no long file starts last while the other worker idles.
LONGEST_FIRST = ("test_dqn.py", "test_evaluate.py", "test_search.py", "test_reliability_soak.py",
                 "test_cli.py", "test_grasp.py", "test_sweep.py", "test_gymnasium.py",
                 "test_hardware_safety.py", "test_retrieval.py", "test_scenes.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file
