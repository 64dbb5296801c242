"""dpdjax: a differentiable JAX simulator of direct position determination (DPD) and a jitted
multi-agent RL trainer that learns station geometry (Li et al. 2021, corrected and extended).

Public API (re-exported here):
  physics:   Scenario, World, make_scenario, mean_signal, synthesize
  estimator: dpd_cost, estimate, rmse
  crlb:      crlb (eq. 15), crlb_fim (Slepian-Bangs), fisher_information (closed form), error_bound,
             error_bounds (a batch of geometries in one world)
  several emitters: MultiScenario, make_multi_scenario, estimate_multi, fisher_information_multi,
             error_bounds_multi (docs/design.md section 4a)

Above the physics, one concept per module: env (the multi-agent environment), baselines
(geometry optimisers), agents (networks, mixer, message, losses), config (TrainConfig, HParams,
PRESETS), train (rollout, losses, updates), evaluation, stats (its summary statistics), runio
(run directories), training_run (one checkpointed run), cli (the dpdjax command), integrations
(JaxMARL, PettingZoo). The design and its equations: docs/design.md.

XLA's defaults stand unless asked otherwise: ``DPDJAX_NO_YNN_FUSIONS=1`` makes this import turn
off XLA:CPU's YNNPACK fusions for the whole process (``dpdjax.xla_options``, which says where
that is faster and where slower); ``dpdjax.crlb.error_bounds``, called directly, is compiled
with 512-bit vectors preferred (the same module). ``DPDJAX_UNROLLED_THREEFRY=1`` makes this
import lower JAX's Threefry hash (every ``jax.random`` call) on CPU with its rounds written out
instead of JAX's rolled loop: the same random bits (``dpdjax.rng.set_threefry_lowering``).
"""

from dpdjax import rng as _rng
from dpdjax import xla_options as _xla_options

_xla_options.apply_if_requested()
_rng.apply_if_requested()

from dpdjax.crlb import (crlb, crlb_closed_form, crlb_fim, error_bound, error_bounds, error_bounds_multi,  # noqa: E402
                         fisher_information, fisher_information_multi)
from dpdjax.estimator import dpd_cost, dpd_statistic, estimate, estimate_multi, rmse  # noqa: E402
from dpdjax.physics import (MultiScenario, Scenario, World, make_multi_scenario, make_scenario,  # noqa: E402
                            mean_signal, synthesize)

__all__ = [
    "Scenario", "World", "make_scenario", "mean_signal", "synthesize",
    "dpd_cost", "dpd_statistic", "estimate", "rmse",
    "crlb", "crlb_fim", "crlb_closed_form", "fisher_information", "error_bound", "error_bounds",
    "MultiScenario", "make_multi_scenario", "estimate_multi", "fisher_information_multi", "error_bounds_multi",
]
__version__ = "0.1.0"
