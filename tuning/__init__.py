"""Gradient-based tuning of the tIDA-PBC gains (built on formation_jax's public API).

``python -m tuning.optimize --agents 64`` is the command line; the pieces:

* `tuning.params`: unconstrained theta <-> (K, Jbar, Rbar), PD/skew by construction;
* `tuning.objective`: docs/model.md's loss over a Monte Carlo batch;
* `tuning.surrogate`: the smooth contractivity barrier;
* `tuning.optimizer`: guarded steps, pure init / update pairs: L-BFGS with a line search
  (`guarded_lbfgs`, the default) or any optax transformation such as Adam (`guarded`);
* `expected_loss`: the loss of identical gains in the paper's setting, in closed form, and
  `best_identical_gains`: its minimum, the target the tuner is held to;
* `tune`: the whole run with validation and checkpoints, stopped by `converged`, `stalled` or the
  step limit;
* `tuning.gain_study`: shared, per-agent and field gains tuned off the ideal network at 64 agents,
  evaluated at 4096 (``python -m tuning.gain_study``).
"""

from . import params as params  # noqa: F401
from ._expected import Optimum as Optimum
from ._expected import best_identical_gains as best_identical_gains
from ._expected import expected_loss as expected_loss
from ._expected import loss_matrix as loss_matrix
from ._tune import TuneConfig as TuneConfig
from ._tune import TuneResult as TuneResult
from ._tune import converged as converged
from ._tune import most_square_mesh as most_square_mesh
from ._tune import stalled as stalled
from ._tune import tune as tune
from .objective import Objective as Objective
from .optimizer import check_feasible as check_feasible
from .optimizer import guarded as guarded
from .optimizer import guarded_lbfgs as guarded_lbfgs
