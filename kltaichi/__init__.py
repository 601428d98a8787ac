"""kltaichi: density-driven multi-agent formation control (Voronoi coverage + KL divergence) in Taichi."""

from .backend import BackendError, init
from .cells import CellIntegrals, GridInputError, VoronoiGrid
from .scenario import Scenario, ScenarioError, load_scenario
from .simulate import Simulation, Trajectory, simulate

__all__ = ["init", "BackendError", "VoronoiGrid", "CellIntegrals", "GridInputError", "Scenario", "ScenarioError",
           "load_scenario", "simulate", "Simulation", "Trajectory"]
__version__ = "0.1.0"
