"""formation_jax: a differentiable simulator of distributed formation control.

Port-Hamiltonian mechanical agents, the timed IDA-PBC law of Javanmardi,
Borja, Yazdanpanah and Scherpen, directed mesh graphs, on diffrax.  See
MODEL.md of the project for every equation and unit.

Importing the package enables float64 in JAX (``jax_enable_x64``): every
number the project compares is float64.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from . import graphs as graphs  # noqa: E402
from .agents import (  # noqa: E402
    MU as MU,
    N0 as N0,
    Agents as Agents,
    CWPotential as CWPotential,
    HillPotential as HillPotential,
    hill as hill,
    mechanical as mechanical,
    orbit_period as orbit_period,
    orbit_radius as orbit_radius,
)
from .analysis import (  # noqa: E402
    amplification as amplification,
    closed_loop_matrix as closed_loop_matrix,
    contractivity_margin as contractivity_margin,
    desired_interconnection as desired_interconnection,
    spectral_abscissa as spectral_abscissa,
)
from .control import (  # noqa: E402
    Gains as Gains,
    gains_from_dict as gains_from_dict,
    load_gains as load_gains,
    paper_gains as paper_gains,
    save_gains as save_gains,
)
from .graphs import Graph as Graph, chain as chain, from_edges as from_edges, mesh as mesh  # noqa: E402
from .network import Network as Network, network as network  # noqa: E402
from .references import GCO as GCO, PCO as PCO, gco as gco, pco as pco, reference_state as reference_state  # noqa: E402
from ._simulate import (  # noqa: E402
    SimulationError as SimulationError,
    Trajectory as Trajectory,
    save_trajectory as save_trajectory,
    simulate as simulate,
    solve as solve,
)
from .scenarios import Scenario as Scenario, paper_sff as paper_sff  # noqa: E402

__version__ = "0.1.0"
