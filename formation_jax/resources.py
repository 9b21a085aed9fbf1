"""Sizing, progress and interrupts of a run: the public face of `formation_jax._budget` and
`formation_jax._progress` (docs/guides/resources.md).

* `check` refuses, in one ``ValueError`` line naming the argument, a run whose `Estimate` does not
  fit in the memory limit (`available_memory`, or a size for `parse_memory`) or whose steps
  exceed the step budget (`FIXED_MAX_STEPS` by default); `estimate_simulation` and
  `estimate_fixed_step` (of a `fixed_step_plan`) give a run's estimate.
* `Progress` is the one-line bar with the time left; `stop_on_signals` makes Ctrl-C end a command
  at once (status 130), waiting for a file being written (`writing`).
"""

from ._budget import FIXED_MAX_STEPS as FIXED_MAX_STEPS
from ._budget import NETWORK_BYTES_PER_AGENT as NETWORK_BYTES_PER_AGENT
from ._budget import STATE_COPIES as STATE_COPIES
from ._budget import Estimate as Estimate
from ._budget import available_memory as available_memory
from ._budget import check as check
from ._budget import check_steps as check_steps
from ._budget import format_bytes as format_bytes
from ._budget import memory_limit_of as memory_limit_of
from ._budget import parse_memory as parse_memory
from ._discrete import estimate as estimate_fixed_step
from ._discrete import make_plan as fixed_step_plan
from ._progress import Progress as Progress
from ._progress import line_open as line_open
from ._progress import on_interrupt as on_interrupt
from ._progress import stop_on_signals as stop_on_signals
from ._progress import writing as writing
from ._simulate import estimate as estimate_simulation

__all__ = [
    "FIXED_MAX_STEPS",
    "NETWORK_BYTES_PER_AGENT",
    "STATE_COPIES",
    "Estimate",
    "available_memory",
    "check",
    "check_steps",
    "memory_limit_of",
    "format_bytes",
    "parse_memory",
    "estimate_fixed_step",
    "fixed_step_plan",
    "estimate_simulation",
    "Progress",
    "line_open",
    "on_interrupt",
    "stop_on_signals",
    "writing",
]
