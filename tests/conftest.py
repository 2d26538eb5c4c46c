"""Suite-wide set-up.

- XLA compiles for speed of compiling, not of running: the suite's programs are small and
  compile-bound on a CPU (LLVM at -O0, no expensive passes, the classic loop emitters halve the
  compile of `SearchEnv.step`; running it is 2-3x slower, which only the soak notices, so the
  soak runs in a process of its own with XLA's defaults). Set before JAX starts its backend;
  subprocesses inherit it.
- One persistent XLA compilation cache for the whole run, shared by both xdist workers and by
  every subprocess a test starts (all inherit the environment variables set here, before the
  workers start): a program that several tests, processes or a run and its resume build is
  compiled once. Made by the first process (the xdist controller), removed when it exits. A
  half-written entry read by another process fails zlib's check and is compiled again.
"""

import atexit
import os
import shutil
import tempfile

FAST_COMPILE = ("--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true "
                "--xla_cpu_use_fusion_emitters=false")
if FAST_COMPILE not in os.environ.get("XLA_FLAGS", ""):  # the workers inherit it
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE}".strip()

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="rfusion-xla-cache-")
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.25"
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


# Test files by their measured CPU seconds on 2 cores (own process and subprocesses, which
# unlike wall time hardly depend on the machine's other load), the longest first; the files left
# out take under 10 s each. `--dist loadfile` hands files to the workers in collection order
# (`--no-loadscope-reorder`; xdist would otherwise sort them by their number of tests), so no
# long file starts last while the other worker idles.
LONGEST_FIRST = ("test_dqn.py", "test_evaluate.py", "test_search.py", "test_reliability_soak.py",
                 "test_cli.py", "test_reliability_kills.py", "test_grasp.py", "test_sweep.py",
                 "test_gymnasium.py", "test_models.py", "test_scenes.py", "test_channel.py",
                 "test_bar.py", "test_dqn_loop.py", "test_retrieval.py",
                 "test_hardware_safety.py", "test_localize.py", "test_grasp_reach.py",
                 "test_hardware_runner.py", "test_ordered.py", "test_camera.py",
                 "test_viewer.py", "test_cloud.py", "test_fusion.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file
