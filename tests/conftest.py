import atexit
import os
import shutil
import tempfile

# The tests compile hundreds of small programs and run most of them for milliseconds, so XLA's
# compile time dominates them.  LLVM's expensive optimisation passes take about a fifth of it
# (measured: the adjoint and reduced-loop tests 83 -> 67 s, the notebooks 151 -> 143 s) and make no
# difference to the numbers (XLA keeps IEEE semantics without them; adaptive, delayed and estimated
# runs of the 8x8 mesh were checked bit for bit); users' runs keep XLA's defaults.  Set before JAX starts
# its backend, here and, through the environment, in every worker, kernel and subprocess.
_FAST_COMPILE = "--xla_llvm_disable_expensive_passes=true"
if _FAST_COMPILE not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FAST_COMPILE).strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import formation_jax  # noqa: E402,F401  (enables x64 too)

# One compilation cache per test session, shared by every process of it: the pytest workers, the
# notebook kernels and the command-line tools run in subprocesses.  It starts empty with each
# session (a run's results never depend on an earlier session, and the user's ~/.cache is not
# written) and a program compiled by one process is read by the others instead of compiled again.
# The first process (pytest-xdist's controller, or a serial pytest) creates and removes it; the
# workers and subprocesses inherit it through the environment.
_SESSION = "FORMATION_JAX_TEST_SESSION_CACHE"
_CACHE = os.environ.get(_SESSION)
if not _CACHE:
    _CACHE = tempfile.mkdtemp(prefix="formation_jax_test_xla_")
    os.environ[_SESSION] = _CACHE
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
os.environ["FORMATION_JAX_CACHE_DIR"] = _CACHE
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
