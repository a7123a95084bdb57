"""Analytic path-following error statistics for planar vehicles (Greytak & Hover, 2009)."""

from ._lqr import design_gains as design_gains
from ._plan import Plan as Plan
from ._plan import paper_plan as paper_plan
from ._propagate import Moments as Moments
from ._propagate import propagate as propagate
from ._vehicle import Vehicle as Vehicle
from ._vehicle import towing_tank as towing_tank

__version__ = "0.1.0"
