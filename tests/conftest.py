"""Test-session settings that only make compiles cheaper; no behaviour under test depends on them.

- LLVM at optimisation level 0 (XLA's own graph passes unchanged): CPU compiles of MJX physics
  and the agent's programs take about half the time; tests run tiny models, so slower code is
  irrelevant.
- A persistent compilation cache for the session (inherited by the subprocesses that tests
  start): the command-line tests run identical programs several times (a run, its interrupted
  twin, the resume), and a cache hit replaces minutes of compile by a file read.
Both are set through the environment before JAX is imported anywhere.
"""

import os
import tempfile

_FAST = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FAST).strip()
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="qttdm-jax-cache-")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")


import pytest  # noqa: E402  (after the environment is set)


@pytest.fixture(scope="session")
def set_up_run(tmp_path_factory):
    """The README's set-up command, shrunk, as a user runs it (from a fresh folder, its relative
    --out, an empty compilation cache): run once, for test_readme's check of the command and
    test_evaluate's evaluation of its checkpoints (a cheetah-run compile costs minutes)."""
    from helpers import run_set_up_command

    cwd = tmp_path_factory.mktemp("set-up")
    return run_set_up_command(cwd, cwd / "xla-cache")
