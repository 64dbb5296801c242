"""Gradient-based geometry optimisation through the differentiable CRLB.

Minimise log B(p_1..p_L), B = ``error_bound(world.scenario(stations))`` (gains and noise
follow the stations through path loss and the noise field), by Adam (optax) with a cosine
learning-rate decay, projecting onto the feasible set (inside the map, outside the forbidden
disc) after every step, with gradient components that push against an active constraint
removed (projected gradient on the active set). Many random starts run vmapped in one jit; the best is returned.

Known optimum in free space (test reference). With the arrays broadside to the emitter and
free-space gains |b|^2 ~ 1/r^2, station l contributes (see :mod:`dpdjax.crlb`)

    F_l = eta(r_l) [ (A / r_l^2) e_perp e_perp^T + B e e^T ],  A = kappa^2 D2,  B = M B2 / c^2,

and writing e e^T = (I + R(2 theta))/2 with R(2 theta) the reflection by angle 2 theta,

    F = a I + Q,   a = sum_l eta(r_l) (A / r_l^2 + B) / 2,   Q traceless symmetric.

trace(F^-1) = 2a / (a^2 - q^2) >= 2 / a with equality iff Q = 0, i.e. iff
sum_l w_l exp(2 i theta_l) = 0 with w_l = eta(r_l)(B - A / r_l^2) (the "balanced angles"
condition of Bishop, Fidan, Anderson, Dogancay and Pathirana, "Optimality analysis of
sensor-target localization geometries", Automatica 46(3), 2010). Since a decreases in every
r_l, the optimum puts all stations on the forbidden circle r = R with equal weights and
sum exp(2 i theta_l) = 0 (e.g. evenly spaced for L >= 3):

    B* = 2 / sqrt(L eta(R) (A / R^2 + B)).

Other systems (``system``, :mod:`dpdjax.systems`; docs/design.md section 4c, "Optimal
geometries per system"). The same argument, trace(F^-1) >= 4 / trace(F) with equality iff F is
a multiple of I, and trace(F) largest with every station on the circle r = R:

* "aoa" (bearings only): F = sum_l w_l e_perp e_perp^T with w_l = eta(r_l) g(r_l) A / r_l^2,
  g = M P / (sigma^2 + M P) the Gaussian-model factor. Optimum: all on r = R and
  sum_l exp(2 i theta_l) = 0 (Bishop et al. 2010, bearing-only, equal ranges);
  B* = 2 / sqrt(L w(R)). L >= 2 (L = 2: 90 deg apart).
* "dpd_unknown_t0": F = F_dpd - (sum beta_l e_l)(sum beta_l e_l)^T / sum beta_l has
  trace(F) <= trace(F_dpd), with equality iff sum_l beta_l e_l = 0. Optimum: all on r = R with
  sum_l e_l = 0 *and* sum_l exp(2 i theta_l) = 0 (evenly spaced for L >= 3; unique up to
  rotation for L = 3, where the dpd optimum is not: e.g. bearings 0, 60, 120 deg are optimal
  for dpd but not here); B* is the dpd value. L >= 3 (L = 2 cannot have both sums zero).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax

import dpdjax.systems as systems
from dpdjax.baselines.common import GeometryResult, feasible_positions, geometry_bound
from dpdjax.crlb import waveform_constants
from dpdjax.physics import SPEED_OF_LIGHT, World, element_offsets, wavenumber

Array = jax.Array


def analytic_optimum_bound(world: World, n_stations: int, system: str = "dpd") -> Array:
    """The free-space optimum B* of ``system`` (module docstring).  [] m.

    "dpd" and "dpd_unknown_t0": B* = 2 / sqrt(L eta(R) (A/R^2 + B)); "aoa":
    B* = 2 / sqrt(L eta(R) g(R) A / R^2), g = M P / (1 + M P), P = |b(R)|^2 S / (J K).
    Valid for a world without low-SNR regions, the emitter at the map centre (arrays
    broadside to it) and L >= 3 (L = 2: stations 90 deg apart, for dpd and aoa only).
    """
    systems.check_system(system)
    if system == "dpd_unknown_t0" and n_stations < 3:
        raise ValueError(f"n_stations: the unknown-t0 optimum needs at least 3 stations, got {n_stations}")
    R = world.forbidden_radius
    energy, b2 = waveform_constants(world.waveform, world.freqs)
    amp = 10.0 ** (world.snr_db / 20.0) * world.ref_distance / R
    eta = 2 * amp ** 2 * energy  # noise floor 1
    d2 = float((element_offsets(world.n_elements, world.carrier_hz) ** 2).sum())
    a = wavenumber(world.carrier_hz) ** 2 * d2
    if system == "aoa":
        mp = world.n_elements * amp ** 2 * energy / world.waveform.size
        return 2.0 / jnp.sqrt(n_stations * eta * mp / (1.0 + mp) * a / R ** 2)
    b = world.n_elements * b2 / SPEED_OF_LIGHT ** 2
    return 2.0 / jnp.sqrt(n_stations * eta * (a / R ** 2 + b))


@functools.partial(jax.jit, static_argnames=("n_stations", "n_starts", "steps", "system", "objective"))
def optimize_geometry(world: World, key: Array, *, n_stations: int, n_starts: int = 64,
                      steps: int = 400, learning_rate: float = 0.05, system: str = "dpd",
                      objective: str = "mean") -> GeometryResult:
    """Projected Adam on log error_bound from ``n_starts`` random feasible starts (vmapped).

    Args:
      world: the world whose bound is minimised (``world`` = the oracle, ``world.empirical()``
        = the empirical-model baseline).
      key: PRNG key for the starts.
      n_stations: L.
      n_starts: random starts, optimised in parallel.
      steps: optimisation steps.
      learning_rate: peak Adam step in km (positions are optimised in km).
      system: the location system whose bound is minimised, one of
        :data:`dpdjax.systems.SYSTEMS`: "dpd" (default) is :func:`dpdjax.crlb.error_bound`,
        exactly as before the keyword existed; the others are
        ``dpdjax.systems.error_bound(scenario, system)``.
      objective: with several emitters (``world.n_emitters`` > 1), how their bounds make the
        objective: "mean" (geometric mean) or "worst" (:func:`dpdjax.baselines.common.geometry_bound`);
        every forbidden disc is a constraint.
    Returns:
      GeometryResult with the best start's stations [L, 2] m, its bound (of ``system``) on
      ``world`` and the best-so-far bound per step.
    """
    systems.check_system(system)
    bound_fn = functools.partial(geometry_bound, world, system=system, objective=objective)
    scale = 1000.0  # optimise in km: unit-scale parameters for Adam
    starts = feasible_positions(key, world, (n_starts, n_stations)) / scale
    opt = optax.adam(optax.cosine_decay_schedule(learning_rate, steps, alpha=1e-3))

    def loss(x):
        return jnp.log(bound_fn(x * scale))

    def project(x):
        return world.project(x * scale) / scale

    def active_set(x, g):
        """Drop gradient components that push against an active constraint, so Adam's
        second moments see only the feasible (tangential) directions."""
        for h in range(world.n_emitters):  # each emitter's forbidden disc
            rel = x - world.emitters[h] / scale
            r = jnp.sqrt(jnp.sum(rel ** 2, -1, keepdims=True))
            out = rel / jnp.maximum(r, 1e-9)
            on_disc = r <= world.forbidden_radius / scale * (1 + 1e-4)
            radial = jnp.sum(g * out, -1, keepdims=True)
            g = jnp.where(on_disc & (radial > 0), g - radial * out, g)
        h = world.half_extent / scale
        on_wall = (jnp.abs(x) >= h * (1 - 1e-6)) & (jnp.sign(x) * -g > 0)
        return jnp.where(on_wall, 0.0, g)

    def one_step(carry, _):
        x, state = carry
        g = jax.vmap(jax.grad(loss))(x)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        g = jax.vmap(active_set)(x, g)
        upd, state = opt.update(g, state, x)
        x = jax.vmap(project)(optax.apply_updates(x, upd))
        b = jax.vmap(lambda xi: bound_fn(xi * scale))(x)
        return (x, state), jnp.min(b)

    (x, _), hist = jax.lax.scan(one_step, (starts, opt.init(starts)), None, length=steps)
    bounds = jax.vmap(lambda xi: bound_fn(xi * scale))(x)
    best = jnp.argmin(bounds)
    return GeometryResult(stations=x[best] * scale, bound=bounds[best], history=hist)
