"""Analytic path-following error statistics for planar vehicles (Greytak & Hover, 2009)."""

from ._library import ManeuverLibrary as ManeuverLibrary
from ._lqr import design_gains as design_gains
from ._model import VehicleModel as VehicleModel
from ._moments import Moments as Moments
from ._moments import RESULTS as RESULTS
from ._montecarlo import Samples as Samples
from ._montecarlo import simulate as simulate
from ._obstacles import Circle as Circle
from ._obstacles import Obstacle as Obstacle
from ._obstacles import Polygon as Polygon
from ._obstacles import Segment as Segment
from ._otter import otter as otter
from ._otter import otter_dynamics as otter_dynamics
from ._otter import otter_parameters as otter_parameters
from ._plan import Plan as Plan
from ._plan import paper_plan as paper_plan
from ._plotting import plot_corridor as plot_corridor
from ._plotting import plot_obstacles as plot_obstacles
from ._propagate import propagate as propagate
from ._quadrature import gauss_hermite as gauss_hermite
from ._quadrature import monte_carlo as monte_carlo
from ._quadrature import normal_nodes as normal_nodes
from ._quadrature import sparse_grid as sparse_grid
from ._quadrature import unscented as unscented
from ._risk import pass_probability as pass_probability
from ._risk import pass_probability_from_moments as pass_probability_from_moments
from ._tune import tune_plan as tune_plan
from ._tune import tune_plans as tune_plans
from ._uncertain import UncertainMoments as UncertainMoments
from ._uncertain import propagate_uncertain as propagate_uncertain
from ._vehicle import Vehicle as Vehicle
from ._vehicle import towing_tank as towing_tank
from ._vehicle import towing_tank_estimated as towing_tank_estimated

__version__ = "0.1.0"
