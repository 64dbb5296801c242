"""Geometry baselines: gradient descent through the CRLB, GA/PSO (evosax), and static rules.

All optimise or score ``error_bound(world.scenario(stations))``; none import the agents.
"""

from dpdjax.baselines.common import GeometryResult, bound_of, feasible_uniform
from dpdjax.baselines.evolution import optimize_ga, optimize_pso
from dpdjax.baselines.gradient import analytic_optimum_bound, optimize_geometry
from dpdjax.baselines.static import circle_geometry, random_geometry

__all__ = ["GeometryResult", "bound_of", "feasible_uniform", "optimize_geometry",
           "analytic_optimum_bound", "optimize_ga", "optimize_pso", "circle_geometry",
           "random_geometry"]
