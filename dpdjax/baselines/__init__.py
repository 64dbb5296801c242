"""Geometry baselines: gradient descent through the CRLB, GA/PSO (evosax), static rules, and
the suite that runs them all on a batch of worlds (:mod:`dpdjax.baselines.suite`).

All optimise or score ``error_bound(world.scenario(stations))``; the algorithms import
neither the agents nor the trainer.
The command line is :mod:`dpdjax.baselines.command` (``python -m dpdjax.baselines``).
"""

from dpdjax.baselines.common import GeometryResult, bound_of, feasible_positions
from dpdjax.baselines.evolution import optimize_ga, optimize_pso
from dpdjax.baselines.gradient import analytic_optimum_bound, optimize_geometry
from dpdjax.baselines.static import circle_geometry, random_geometry
from dpdjax.baselines.suite import METHODS, SuiteBudget, SuiteResult, run_suite

__all__ = ["GeometryResult", "bound_of", "feasible_positions", "optimize_geometry",
           "analytic_optimum_bound", "optimize_ga", "optimize_pso", "circle_geometry",
           "random_geometry", "METHODS", "SuiteBudget", "SuiteResult", "run_suite"]
