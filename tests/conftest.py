import atexit
import os
import shutil
import tempfile

# The tests compile hundreds of small programs and run most of them for milliseconds, so XLA's
# compile time dominates them (about 400 of the suite's 740 CPU seconds).  Two XLA flags cut it:
# * LLVM's expensive optimisation passes off: about a fifth of the compile time (the adjoint and
#   reduced-loop tests 83 -> 67 s, the notebooks 151 -> 143 s), no difference to the numbers
#   (adaptive, delayed and estimated runs of the 8x8 mesh checked bit for bit);
# * XLA CPU's older elemental emitters instead of its fusion emitters: about a third of the
#   backend compile time (8x8 mesh: a delayed and an estimated program 1.18 -> 0.82 s, two
#   adaptive ones 3.15 -> 2.03 s; the whole suite 380 -> 325 s on 2 cores).  These are two
#   code generators of the same HLO; they round differently in the last bit (delayed, sampled,
#   drops, saturated runs and a loss gradient of the 8x8 mesh differ by 1 ulp here and there;
#   adaptive ideal, estimated and per-agent runs are bit for bit equal).  No test's tolerance is
#   that tight, and tests of bit-for-bit reproducibility compare runs under the same flags.
# Users' runs keep XLA's defaults.  Set before JAX starts its backend, here and, through the
# environment, in every worker, kernel and subprocess.
_FAST_COMPILE = "--xla_llvm_disable_expensive_passes=true --xla_cpu_use_fusion_emitters=false"
if _FAST_COMPILE not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FAST_COMPILE).strip()
# LLVM's optimisations off too (`--xla_backend_optimization_level=0`), in the pytest processes and
# the command-line subprocesses of the tests, which compile many small programs and run each
# briefly: the whole suite 566 -> 438 s on 2 cores (one run each); six of the subprocess tests
# (sharded and two-process Monte Carlo, the sweep on two processes, the compilation cache) 76-83 ->
# 69-71 s.  The notebook kernels run longer programs (a tuning run, a Monte Carlo batch: notebooks
# 03 and 04 took 37 and 13 s with LLVM's optimisations, 50 and 23 s without) and keep them:
# tests/test_notebooks.py takes the flag out of their environment.
_NO_OPT = "--xla_backend_optimization_level=0"
os.environ["XLA_FLAGS"] = os.environ["XLA_FLAGS"].replace(_NO_OPT, "").strip() + " " + _NO_OPT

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
