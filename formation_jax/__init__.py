"""formation_jax: a differentiable simulator of distributed formation control.

Port-Hamiltonian mechanical agents, the timed IDA-PBC law of Javanmardi,
Borja, Yazdanpanah and Scherpen, directed mesh graphs, on diffrax.  See
docs/model.md for every equation and unit.

Importing the package enables float64 in JAX (``jax_enable_x64``): every
number the project compares is float64.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from . import cli as cli  # noqa: E402
from . import distributed as distributed
from . import graphs as graphs
from . import pde as pde
from . import resources as resources
from ._discrete import FixedStep as FixedStep
from ._link import LinkResponse as LinkResponse
from ._link import link_response as link_response
from ._shard import shard_agents as shard_agents
from ._simulate import SimulationError as SimulationError  # noqa: E402
from ._simulate import Trajectory as Trajectory
from ._simulate import astype as astype
from ._simulate import needs_discrete as needs_discrete
from ._simulate import save_trajectory as save_trajectory
from ._simulate import simulate as simulate
from ._simulate import solve as solve
from ._solvers import AffineTsit5 as AffineTsit5
from ._solvers import FusedTsit5 as FusedTsit5
from ._solvers import RowAffineTerm as RowAffineTerm
from ._solvers import rms_norm as rms_norm
from .agents import MU as MU  # noqa: E402
from .agents import N0 as N0
from .agents import Agents as Agents
from .agents import CWPotential as CWPotential
from .agents import HillPotential as HillPotential
from .agents import hill as hill
from .agents import mechanical as mechanical
from .agents import orbit_period as orbit_period
from .agents import orbit_radius as orbit_radius
from .agents import ss_coefficient as ss_coefficient
from .analysis import amplification as amplification  # noqa: E402
from .analysis import closed_loop_matrix as closed_loop_matrix
from .analysis import contractivity_margin as contractivity_margin
from .analysis import control_deviation_matrix as control_deviation_matrix
from .analysis import desired_interconnection as desired_interconnection
from .analysis import spectral_abscissa as spectral_abscissa
from .comm import Comm as Comm  # noqa: E402
from .comm import Noise as Noise
from .comm import Saturation as Saturation
from .control import Gains as Gains  # noqa: E402
from .control import gains_from_dict as gains_from_dict
from .control import load_gains as load_gains
from .control import paper_gains as paper_gains
from .control import save_gains as save_gains
from .graphs import Graph as Graph  # noqa: E402
from .graphs import chain as chain
from .graphs import from_edges as from_edges
from .graphs import mesh as mesh
from .network import Network as Network  # noqa: E402
from .network import network as network
from .references import GCO as GCO  # noqa: E402
from .references import PCO as PCO
from .references import gco as gco
from .references import pco as pco
from .references import reference_state as reference_state
from .scenarios import Scenario as Scenario  # noqa: E402
from .scenarios import paper_sff as paper_sff

__version__ = "0.1.0"
