import atexit
import os
import shutil
import tempfile

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import formation_jax  # noqa: E402,F401  (enables x64 too)

# The command-line tools run in subprocesses keep their compiled programs in a cache that starts
# empty with each test session (so a run's results never depend on an earlier session, and the
# user's ~/.cache is not written); repeated shapes across tests then skip their compiles.
_CACHE = tempfile.mkdtemp(prefix="formation_jax_test_xla_")
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
os.environ["FORMATION_JAX_CACHE_DIR"] = _CACHE
