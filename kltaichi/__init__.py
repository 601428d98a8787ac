"""kltaichi: density-driven multi-agent formation control (Voronoi coverage + KL divergence) in Taichi."""

from .backend import BackendError, init
from .cells import CellIntegrals, GridInputError, VoronoiGrid

__all__ = ["init", "BackendError", "VoronoiGrid", "CellIntegrals", "GridInputError"]
__version__ = "0.1.0"
