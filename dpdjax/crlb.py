"""Cramér–Rao bound on the emitter position: eq. 15 (corrected), Slepian–Bangs, closed form.

Three independent routes to the same 2x2 bound (docs/design.md section 4):

* :func:`crlb` — the corrected eq. 15 with explicit matrices (rows ordered (j, l, m)):

      A_bar = W_bar^-1/2 Gamma H,   D_bar = W_bar^-1/2 [dGamma/dx, dGamma/dy] (I_2 (x) H),
      Omega = P_perp D_bar (I_2 (x) b),   P_perp = I - A_bar A_bar^+,
      CRLB  = (1 / 2K) [Re(Omega^H Omega)]^-1,    W_bar = G^-1 (x) W,  G = diag(S_j / K).

* :func:`crlb_fim` — the Slepian–Bangs Fisher information FIM = 2 Re(J^H W^-1 J) over
  (x, y, Re b_l, Im b_l), J = ``jax.jacfwd`` of :func:`dpdjax.physics.mean_signal`, with the
  gains Schur-complemented out.

* :func:`fisher_information` — the closed form. For a centred ULA and frequency-flat unknown
  gains, concentrating out b_l removes the weighted means of the phase derivatives, and the
  cross terms vanish (sum_m d_m = 0), so station l contributes a rank-one bearing (AOA) term
  and a rank-one range (TOA) term:

      F_l = eta_l [ kappa^2 D2 sin^2(gamma_l) / r_l^2  e_perp e_perp^T  +  M B2 / c^2  e e^T ],
      eta_l = 2 |b_l|^2 S / sigma_l^2,   S = sum_jk |s(j,k)|^2,   D2 = sum_m d_m^2,
      B2 = sum_j S_j (w_j - w_bar)^2 / S,   w_bar = sum_j S_j w_j / S,

  with r_l the range, e the unit vector from station to emitter, e_perp its normal and
  gamma_l the angle between the array axis and e. It is exact for this module's model, costs
  O(L) per geometry and is accurate in float32 (no large phases, no cancellation), so
  :func:`error_bound` uses it. Eq. 15 stays as the general reference path.

All three are differentiable in the stations and the emitter and never return NaN: ranges
are floored at ``MIN_RANGE`` and a singular information matrix gives a bound of +inf with a
zero (finite) gradient.

Several emitters (section "SEVERAL EMITTERS"; docs/design.md section 4): the 2H x 2H information
on all positions with the gains [L, H] as nuisance, in closed form (:func:`fisher_information_multi`,
array and waveform cross-ambiguity moments) and by autodiff (:func:`slepian_bangs_multi`), and
per-emitter bounds (:func:`error_bounds_multi`).
"""

from __future__ import annotations

import math
from typing import Tuple

import jax
import jax.numpy as jnp

from dpdjax.physics import (SPEED_OF_LIGHT, Scenario, World, direction, element_offsets,
                            mean_signal, response, safe_norm, wavenumber)
from dpdjax.physics import MultiScenario, effective_energy, mean_signal_multi, waveform_gram
from dpdjax.xla_options import WIDE_VECTORS, jit_with_options

Array = jax.Array

MIN_RANGE = 1e-3  # m; the far-field model is meaningless closer than this anyway


def _safe_inv2(f: Array) -> Array:
    """Inverse of a symmetric 2x2 matrix; +inf entries where it is singular (finite grads)."""
    det = f[..., 0, 0] * f[..., 1, 1] - f[..., 0, 1] * f[..., 1, 0]
    scale = jnp.abs(f[..., 0, 0]) + jnp.abs(f[..., 1, 1])
    ok = det > 1e-12 * scale ** 2 if f.dtype == jnp.float64 else det > 1e-7 * scale ** 2
    det_safe = jnp.where(ok, det, 1.0)
    adj = jnp.stack([jnp.stack([f[..., 1, 1], -f[..., 0, 1]], -1),
                     jnp.stack([-f[..., 1, 0], f[..., 0, 0]], -1)], -2)
    inv = adj / det_safe[..., None, None]
    return jnp.where(ok[..., None, None], inv, jnp.inf)


def _trace_inv2(f: Array) -> Array:
    """trace(F^-1) for symmetric 2x2 F; +inf where singular, with a zero gradient there."""
    return _trace_inv2_entries(f[..., 0, 0], f[..., 1, 1], f[..., 0, 1] * f[..., 1, 0])


def _trace_inv2_entries(f00: Array, f11: Array, f01_sq: Array) -> Array:
    """trace(F^-1) from the entries of symmetric 2x2 F (``f01_sq`` = F01 F10); +inf where
    singular, with a zero gradient there."""
    det = f00 * f11 - f01_sq
    tr = f00 + f11
    ok = det > 1e-12 * tr ** 2 if det.dtype == jnp.float64 else det > 1e-7 * tr ** 2
    ok = ok & (tr > 0)
    return jnp.where(ok, tr / jnp.where(ok, det, 1.0), jnp.inf)


def _bound_of_trace(t: Array) -> Array:
    """sqrt(trace CRLB), +inf (zero gradient) where the trace is not finite."""
    finite = jnp.isfinite(t)
    return jnp.where(finite, jnp.sqrt(jnp.where(finite, t, 1.0)), jnp.inf)


# ---------------------------------------------------------------------------------------
# EQ. 15, THE REFERENCE PATH
# ---------------------------------------------------------------------------------------
def response_gradient(scenario: Scenario, point: Array) -> Array:
    """d gamma / d point for all stations, analytically: [2, L, J, M] complex.

    d gamma_l(j,m)/dp = i gamma_l(j,m) [kappa d_m grad(u_l . e_l) - (w_j / c) e_l],
    grad(u_l . e_l) = (u_l - (u_l . e_l) e_l) / r_l.
    """
    gam = response(scenario, point)  # [L, J, M]
    r, e = jax.vmap(direction, in_axes=(0, None))(scenario.stations, point)  # [L], [L, 2]
    r = jnp.maximum(r, MIN_RANGE)
    axis = jnp.stack([jnp.cos(scenario.array_angles), jnp.sin(scenario.array_angles)], -1)
    cos_t = jnp.sum(axis * e, -1)
    grad_cos = (axis - cos_t[:, None] * e) / r[:, None]  # [L, 2]
    d = jnp.asarray(element_offsets(scenario.n_elements, scenario.carrier_hz), dtype=r.dtype)
    kappa = wavenumber(scenario.carrier_hz)
    w = 2 * jnp.pi * scenario.freqs
    # dphase[c, l, j, m] (real): the derivative of the total phase along coordinate c.
    dphase = (kappa * grad_cos.T[:, :, None, None] * d[None, None, None, :]
              - (w[None, None, :, None] / SPEED_OF_LIGHT) * e.T[:, :, None, None])
    return 1j * gam[None] * dphase


@jax.jit
def crlb(scenario: Scenario) -> Array:
    """Corrected eq. 15: the CRLB on the emitter position, with explicit projector.  -> [2,2] m^2.

    O((JLM)^2 L) per geometry: the general reference path. Use :func:`crlb_closed_form` or
    :func:`error_bound` in loops.
    """
    L, J, K, M = scenario.n_stations, scenario.n_bins, scenario.n_snapshots, scenario.n_elements
    s_j = jnp.sum(jnp.abs(scenario.waveform) ** 2, axis=-1)  # [J]
    gam = response(scenario, scenario.emitter)  # [L, J, M]
    dgam = response_gradient(scenario, scenario.emitter)  # [2, L, J, M]
    # W_bar^-1/2 on rows (j, l, m): sqrt(S_j / K) / sigma_l.
    wis = jnp.sqrt(s_j / K)[:, None, None] / jnp.sqrt(scenario.noise_var)[None, :, None]  # [J, L, 1]
    eye_l = jnp.eye(L, dtype=gam.dtype)
    # Gamma H: column l' holds station l' rows only.
    gam_jlm = jnp.transpose(gam, (1, 0, 2))  # [J, L, M]
    a_bar = (wis * gam_jlm)[..., None] * eye_l[None, :, None, :]  # [J, L, M, L']
    a_bar = a_bar.reshape(J * L * M, L)
    dgam_jlm = jnp.transpose(dgam, (0, 2, 1, 3))  # [2, J, L, M]
    d_cols = (wis[None] * dgam_jlm)[..., None] * eye_l[None, None, :, None, :]  # [2, J, L, M, L']
    d_bar = jnp.concatenate([d_cols[0].reshape(J * L * M, L), d_cols[1].reshape(J * L * M, L)], axis=1)
    zeros = jnp.zeros((L,), scenario.gains.dtype)
    i2_b = jnp.stack([jnp.concatenate([scenario.gains, zeros]), jnp.concatenate([zeros, scenario.gains])], 1)
    p_perp = jnp.eye(J * L * M, dtype=a_bar.dtype) - a_bar @ jnp.linalg.pinv(a_bar)
    omega = p_perp @ d_bar @ i2_b.astype(a_bar.dtype)  # [JLM, 2]
    info = 2 * K * jnp.real(jnp.conj(omega).T @ omega)
    return _safe_inv2(info)


# ---------------------------------------------------------------------------------------
# SLEPIAN-BANGS BY AUTODIFF
# ---------------------------------------------------------------------------------------
@jax.jit
def crlb_fim(scenario: Scenario) -> Array:
    """CRLB from the Slepian–Bangs Fisher information of ``mean_signal``.  -> [2,2] m^2.

    FIM = 2 Re(J^H W^-1 J) over theta = (x, y, Re b_1..L, Im b_1..L), J = d mean / d theta by
    ``jax.jacfwd``; the position block of FIM^-1 is the inverse Schur complement
    F_pp - F_pb F_bb^-1 F_bp.
    """
    L = scenario.n_stations
    gains = scenario.gains

    def mean_of(theta):
        b = theta[2:2 + L] + 1j * theta[2 + L:]
        sc = scenario.replace(emitter=theta[:2], gains=b.astype(gains.dtype))
        return mean_signal(sc)

    theta = jnp.concatenate([scenario.emitter, jnp.real(gains), jnp.imag(gains)])
    jac = jax.jacfwd(mean_of)(theta)  # [L, J, K, M, P]
    w_inv = (1.0 / scenario.noise_var)[:, None, None, None, None]
    jac2 = jac.reshape(-1, theta.shape[0])
    fim = 2 * jnp.real(jnp.conj(jac2).T @ (w_inv * jac).reshape(-1, theta.shape[0]))
    f_pp, f_pb, f_bb = fim[:2, :2], fim[:2, 2:], fim[2:, 2:]
    schur = f_pp - f_pb @ jnp.linalg.solve(f_bb, f_pb.T)
    return _safe_inv2(schur)


# ---------------------------------------------------------------------------------------
# CLOSED FORM, THE FAST PATH
# ---------------------------------------------------------------------------------------
def waveform_constants(waveform: Array, freqs: Array):
    """(S, B2): total energy sum_jk |s|^2 and rms angular bandwidth^2 (rad^2/s^2) of a waveform."""
    s_j = jnp.sum(jnp.abs(waveform) ** 2, axis=-1)
    total = jnp.sum(s_j)
    w = 2 * jnp.pi * (freqs - jnp.mean(freqs))  # pre-centring keeps float32 exact for offset bins
    w_bar = jnp.sum(s_j * w) / total
    b2 = jnp.sum(s_j * (w - w_bar) ** 2) / total
    return total, b2


def station_fisher(station: Array, array_angle: Array, gain: Array, noise_var: Array, emitter: Array,
                   *, energy: Array, bandwidth2: Array, n_elements: int, carrier_hz: float) -> Array:
    """Fisher information on the emitter position from one station (closed form).  -> [2,2] 1/m^2.

    F = eta [kappa^2 D2 sin^2(gamma) / r^2 e_perp e_perp^T + M B2 / c^2 e e^T],
    eta = 2 |b|^2 S / sigma^2 (see the module docstring).
    """
    r, e = direction(station, emitter)
    r = jnp.maximum(r, MIN_RANGE)
    e_perp = jnp.stack([-e[1], e[0]])
    axis = jnp.stack([jnp.cos(array_angle), jnp.sin(array_angle)])
    sin_g = jnp.dot(axis, e_perp)
    bearing_coef, range_coef = _closed_form_coefficients(n_elements, carrier_hz, bandwidth2)
    eta = 2 * (jnp.real(gain) ** 2 + jnp.imag(gain) ** 2) * energy / noise_var
    bearing = bearing_coef * sin_g ** 2 / r ** 2
    return eta * (bearing * jnp.outer(e_perp, e_perp) + range_coef * jnp.outer(e, e))


def _closed_form_coefficients(n_elements: int, carrier_hz: float, bandwidth2: Array):
    """(kappa^2 D2 [rad^2], M B2 / c^2 [1/m^2]): the bearing and range terms' constants of
    :func:`station_fisher`."""
    d = element_offsets(n_elements, carrier_hz)
    return wavenumber(carrier_hz) ** 2 * float((d ** 2).sum()), n_elements * bandwidth2 / SPEED_OF_LIGHT ** 2


@jax.jit
def fisher_information(scenario: Scenario) -> Array:
    """Closed-form Fisher information on the emitter position, sum of :func:`station_fisher`.  [2,2]."""
    energy, b2 = waveform_constants(scenario.waveform, scenario.freqs)
    fn = lambda st, ang, g, nv: station_fisher(st, ang, g, nv, scenario.emitter, energy=energy,
                                               bandwidth2=b2, n_elements=scenario.n_elements,
                                               carrier_hz=scenario.carrier_hz)
    per_station = jax.vmap(fn)(scenario.stations, scenario.array_angles, scenario.gains, scenario.noise_var)
    return jnp.sum(per_station, axis=0)


@jax.jit
def crlb_closed_form(scenario: Scenario) -> Array:
    """CRLB = inverse of :func:`fisher_information`.  -> [2,2] m^2."""
    return _safe_inv2(fisher_information(scenario))


@jax.jit
def error_bound(scenario: Scenario) -> Array:
    """Position error bound sqrt(trace CRLB) in metres (an RMSE bound).  -> [].

    Closed form, O(L); differentiable in stations and emitter; +inf (zero gradient) for a
    geometry without full position information, never NaN.

    Example:
      >>> world = World.default()
      >>> error_bound(world.scenario(jnp.array([[1500., 0.], [-750., 1300.], [-750., -1300.]])))
    """
    return _bound_of_trace(_trace_inv2(fisher_information(scenario)))


@jit_with_options(WIDE_VECTORS)
def error_bounds(world: World, stations: Array) -> Array:
    """Error bounds of many geometries in one world: ``error_bound(world.scenario(s))`` for each
    geometry s, computed as one batch.  stations [..., L, 2] m -> [...] m.

    The same closed form and the same world fields (noise field, free-space gains, arrays
    broadside to the map centre, the first emitter), with the per-station terms written as
    rational functions of the coordinates (:func:`_station_terms`: no square root, two divisions
    a station) and the sum over stations written out, so every intermediate is a [G] vector
    over the geometries and XLA compiles the batch into a few elementwise loops that vectorise
    over G (``jax.vmap`` of :func:`error_bound` leaves axes of 2, 3 and R minor). Two terms of
    the per-scenario path are not computed because the bound does not use them: the gains'
    phase (only |b|^2 enters, ``World.gain_scale^2 / r^2``) and the angles' trigonometry.
    Agrees with the per-scenario path to float32 rounding and has the same guards (+inf and a
    zero gradient for a singular geometry; the bearing term's range floored at ``MIN_RANGE``,
    the gains' at one wavelength; a station on the emitter looks along +x, one at the map
    centre has the axis (0, 1)). ``jax.grad`` of ``error_bounds(world, s).sum()`` gives every
    geometry's gradient [..., L, 2] in one pass. Called directly (outside any JAX transformation)
    it is compiled with 512-bit vectors preferred (``dpdjax.xla_options.WIDE_VECTORS``: ~1.45x
    faster on an AVX-512 machine); inside ``jax.jit``, ``jax.grad`` or ``jax.vmap`` it is the same
    program with the caller's options. ``benchmarks/README.md`` has its timing against the same
    arithmetic in NumPy.
    """
    lead = stations.shape[:-2]
    flat = stations.reshape((-1,) + stations.shape[-2:])
    energy, b2 = waveform_constants(world.waveform, world.freqs)
    bearing_coef, range_coef = _closed_form_coefficients(world.n_elements, world.carrier_hz, b2)
    scale = 2 * energy * world.gain_scale ** 2  # eta r^2 sigma^2: eta = scale / (r^2 sigma^2)
    f00 = f11 = f01 = 0.0
    for l in range(flat.shape[-2]):
        a, b, c = _station_terms(world, flat[:, l, 0], flat[:, l, 1], scale, bearing_coef, range_coef)
        f00, f11, f01 = f00 + a, f11 + b, f01 + c
    return _bound_of_trace(_trace_inv2_entries(f00, f11, f01 * f01)).reshape(lead)


LN10_OVER_10 = math.log(10.0) / 10.0  # 10^(x / 10) = exp(x ln(10) / 10)


def _station_terms(world: World, x: Array, y: Array, scale: Array, bearing_coef: Array,
                   range_coef: Array) -> Tuple[Array, Array, Array]:
    """One station's entries (F00, F11, F01) of :func:`station_fisher`, for stations at ``x``,
    ``y`` (same shape S, m) in ``world``.  -> three S arrays, 1/m^2.

    With d = emitter - p (squared range q_d = |d|^2) and the broadside axis (y, -x) / |p|
    (:func:`dpdjax.physics.broadside_axes_xy`), sin(gamma) = -(p . d) / (|p| |d|), so

        eta e e^T = 2 S |b|^2 / sigma^2 d d^T / q_d,    |b|^2 = gain_scale^2 / max(q_d, lambda^2),
        bearing term = eta kappa^2 D2 (p . d)^2 / (|p|^2 q_d max(q_d, MIN_RANGE^2)) e_perp e_perp^T,

    rational in the coordinates (two divisions: 1 / q_d and (p . d) / |p|^2). At d = 0 the
    direction is +x (d -> (1, 0), q_d -> 1, as :func:`dpdjax.physics.direction`), |b|^2 is
    ``gain_scale^2 / lambda^2`` and the range of the bearing term ``MIN_RANGE``; at p = 0 the
    axis is (0, 1) (p -> (-1, 0), |p|^2 -> 1).
    """
    inv_noise_var = jnp.exp(world.noise_db_xy(x, y) * -LN10_OVER_10)
    dx, dy = world.emitter[0] - x, world.emitter[1] - y
    sq = dx * dx + dy * dy
    on = sq > 0
    dx, dy = jnp.where(on, dx, 1.0), jnp.where(on, dy, 0.0)
    # every denominator is ~ a squared range, so the gradient's denominator^-2 stays in float32's range
    inv_sq = 1.0 / jnp.where(on, sq, 1.0)
    inv_gain_range = jnp.where(on, jnp.minimum(inv_sq, 1.0 / world.wavelength ** 2), 1.0 / world.wavelength ** 2)
    inv_bearing_range = jnp.where(on, jnp.minimum(inv_sq, 1.0 / MIN_RANGE ** 2), 1.0 / MIN_RANGE ** 2)
    p2 = x * x + y * y
    off_centre = p2 > 0
    px, py, p2 = jnp.where(off_centre, x, -1.0), jnp.where(off_centre, y, 0.0), jnp.where(off_centre, p2, 1.0)
    pd = px * dx + py * dy
    sin2 = (pd / p2) * (pd * inv_sq)  # sin^2(gamma)
    ranging = scale * inv_noise_var * inv_gain_range * inv_sq  # eta / q_d
    bearing = ranging * bearing_coef * sin2 * inv_bearing_range
    ranging = ranging * range_coef
    return bearing * (dy * dy) + ranging * (dx * dx), bearing * (dx * dx) + ranging * (dy * dy), (ranging - bearing) * (dx * dy)


__all__ = ["crlb", "crlb_fim", "crlb_closed_form", "fisher_information", "station_fisher",
           "error_bound", "error_bounds", "waveform_constants", "response_gradient", "safe_norm", "MIN_RANGE"]


# ---------------------------------------------------------------------------------------
# SEVERAL EMITTERS (docs/design.md section 4)
# ---------------------------------------------------------------------------------------
# Parameters: all positions theta = (x_1, y_1, ..., x_H, y_H) (the 2H axis of every matrix
# below, emitter-major) and the complex gains b_lh [L, H] as nuisance. The gains are per
# station, so the nuisance block is block diagonal over stations and the Schur complement is a
# sum of per-station terms; within a station it couples the emitters through the waveform
# cross-correlations Q_j[h, h'] (physics.waveform_gram).


def station_fisher_multi(station: Array, array_angle: Array, gains: Array, noise_var: Array, emitters: Array,
                         *, gram: Array, freqs: Array, n_elements: int, carrier_hz: float) -> Array:
    """Fisher information on all H positions from one station, gains concentrated out.  -> [2H, 2H] 1/m^2.

    Closed form (docs/design.md section 4, "Several emitters"). With x_h = b_h gamma(p_h) s_h the
    mean of emitter h, the derivatives are i b_h x_h g_h with the phase gradient
    g_h,jm = kb_h d_m e_perp,h - (w_j / c) e_h, kb_h = kappa sin(gamma_h) / r_h. All sums over
    (j, k, m) reduce to products of array and waveform cross-ambiguity moments of each pair:

        A_p[h,h'] = sum_m d_m^p exp(i kappa d_m (cos gamma_h' - cos gamma_h)),
        C_q[h,h'] = sum_j w^_j^q Q_j[h,h'] exp(-i w_j (tau_h' - tau_h)),   w^_j = w_j - mean(w),

    (p, q = 0, 1, 2), giving T = X^H X = A_0 C_0 [H,H], V = X^H D [H, 2H], G = D^H D [2H, 2H], and

        F = (2 / sigma^2) Re(G - V^H T^-1 V).

    (Centring w is exact: the constant part of the range gradient is a gain-phase direction and
    the Schur complement projects it out.) With orthogonal waveforms (Q_j diagonal) it splits
    into H blocks equal to :func:`station_fisher`.

    Args:
      station: [2] m; array_angle: [] rad; gains: [H] complex b_lh; noise_var: [] sigma_l^2;
      emitters: [H, 2] m; gram: [J, H, H] Q_j; freqs: [J] Hz.
    """
    H = emitters.shape[0]
    r, e = jax.vmap(direction, in_axes=(None, 0))(station, emitters)  # [H], [H, 2]
    r = jnp.maximum(r, MIN_RANGE)
    e_perp = jnp.stack([-e[:, 1], e[:, 0]], -1)
    axis = jnp.stack([jnp.cos(array_angle), jnp.sin(array_angle)])
    cos_g, sin_g = e @ axis, e_perp @ axis
    kappa = wavenumber(carrier_hz)
    d = jnp.asarray(element_offsets(n_elements, carrier_hz), dtype=r.dtype)
    kb = kappa * sin_g / r  # [H]
    # Array moments A_p [H, H].
    arr = jnp.exp(1j * kappa * d * (cos_g[None, :] - cos_g[:, None])[..., None])  # [H, H, M]
    a0, a1, a2 = jnp.sum(arr, -1), jnp.sum(arr * d, -1), jnp.sum(arr * d ** 2, -1)
    # Waveform cross-ambiguity moments C_q [H, H].
    w = 2 * jnp.pi * freqs
    wc = 2 * jnp.pi * (freqs - jnp.mean(freqs))
    dtau = (r[None, :] - r[:, None]) / SPEED_OF_LIGHT
    amb = jnp.transpose(gram, (1, 2, 0)) * jnp.exp(-1j * w * dtau[..., None])  # [H, H, J]
    c0, c1, c2 = jnp.sum(amb, -1), jnp.sum(amb * wc, -1), jnp.sum(amb * wc ** 2, -1)
    inv_c = 1.0 / SPEED_OF_LIGHT
    t = a0 * c0
    bear = kb[:, None] * e_perp  # [H, 2]: bearing part of g per unit d_m
    rng = inv_c * e  # [H, 2]: range part of g per unit (-w^_j)
    v = 1j * gains[None, :, None] * (bear[None] * (a1 * c0)[..., None] - rng[None] * (a0 * c1)[..., None])
    outer = lambda x, y, m: x[:, :, None, None] * y[None, None, :, :] * m[:, None, :, None]
    g = (jnp.conj(gains)[:, None, None, None] * gains[None, None, :, None]
         * (outer(bear, bear, a2 * c0) - outer(bear, rng, a1 * c1) - outer(rng, bear, a1 * c1)
            + outer(rng, rng, a0 * c2)))
    v = v.reshape(H, 2 * H)
    g = g.reshape(2 * H, 2 * H)
    schur = g - jnp.conj(v).T @ jnp.linalg.solve(t, v)
    return 2.0 / noise_var * jnp.real(schur)


@jax.jit
def fisher_information_multi(ms: MultiScenario) -> Array:
    """Closed-form 2H x 2H Fisher information on all emitter positions (gains as nuisance).

    Sum over stations of :func:`station_fisher_multi`; O(L H^2 (J + M)) after the Gram matrices.
    Rows and columns ordered (x_1, y_1, ..., x_H, y_H). For H = 1 it is :func:`fisher_information`.
    """
    gram = waveform_gram(ms.waveforms)
    fn = lambda st, ang, g, nv: station_fisher_multi(st, ang, g, nv, ms.emitters, gram=gram, freqs=ms.freqs,
                                                     n_elements=ms.n_elements, carrier_hz=ms.carrier_hz)
    return jnp.sum(jax.vmap(fn)(ms.stations, ms.array_angles, ms.gains, ms.noise_var), axis=0)


@jax.jit
def slepian_bangs_multi(ms: MultiScenario) -> Array:
    """The same 2H x 2H information by autodiff: Slepian-Bangs on :func:`mean_signal_multi`.

    FIM = 2 Re(J^H W^-1 J) over theta = (positions [2H], Re b [LH], Im b [LH]), J by
    ``jax.jacfwd``, then the Schur complement F_pp - F_pb F_bb^-1 F_bp.  -> [2H, 2H] 1/m^2.
    """
    H, L = ms.n_emitters, ms.n_stations
    gains = ms.gains

    def mean_of(theta):
        em = theta[:2 * H].reshape(H, 2)
        b = (theta[2 * H:2 * H + L * H] + 1j * theta[2 * H + L * H:]).reshape(L, H)
        return mean_signal_multi(ms.replace(emitters=em, gains=b.astype(gains.dtype)))

    theta = jnp.concatenate([ms.emitters.reshape(-1), jnp.real(gains).reshape(-1), jnp.imag(gains).reshape(-1)])
    jac = jax.jacfwd(mean_of)(theta)  # [L, J, K, M, P]
    w_inv = (1.0 / ms.noise_var)[:, None, None, None, None]
    n_p = theta.shape[0]
    fim = 2 * jnp.real(jnp.conj(jac.reshape(-1, n_p)).T @ (w_inv * jac).reshape(-1, n_p))
    f_pp, f_pb, f_bb = fim[:2 * H, :2 * H], fim[:2 * H, 2 * H:], fim[2 * H:, 2 * H:]
    return f_pp - f_pb @ jnp.linalg.solve(f_bb, f_pb.T)


def _safe_inv_spd(f: Array) -> Tuple[Array, Array]:
    """(F^-1, ok) for a symmetric positive semi-definite F [n, n]; +inf entries where singular.

    Jacobi-scaled Cholesky: singular (or numerically singular, relative pivot below 1e-12 in
    float64, 1e-7 in float32) gives ok = False, an all-inf inverse and a zero gradient.
    """
    n = f.shape[-1]
    diag = jnp.diagonal(f)
    pos = jnp.all(diag > 0)
    s = jnp.sqrt(jnp.where(diag > 0, diag, 1.0))
    fs = f / (s[:, None] * s[None, :])
    chol = jnp.linalg.cholesky(jax.lax.stop_gradient(fs))
    tol = 1e-12 if f.dtype == jnp.float64 else 1e-7
    pivots = jnp.diagonal(chol) ** 2
    ok = pos & jnp.all(jnp.isfinite(chol)) & jnp.all(pivots > tol)
    fs_safe = jnp.where(ok, fs, jnp.eye(n, dtype=f.dtype))
    inv = jnp.linalg.inv(fs_safe) / (s[:, None] * s[None, :])
    return jnp.where(ok, inv, jnp.inf), ok


def _block_bounds(f: Array) -> Array:
    """sqrt(trace) of each 2x2 diagonal block of F^-1, F [2H, 2H] -> [H] m (+inf if singular)."""
    inv, ok = _safe_inv_spd(f)
    H = f.shape[-1] // 2
    blocks = inv.reshape(H, 2, H, 2)
    tr = jnp.stack([blocks[h, 0, h, 0] + blocks[h, 1, h, 1] for h in range(H)])
    good = ok & jnp.all(tr > 0)
    return jnp.where(good, jnp.sqrt(jnp.where(good, tr, 1.0)), jnp.inf)


@jax.jit
def crlb_multi(ms: MultiScenario) -> Array:
    """Joint CRLB on all positions: inverse of :func:`fisher_information_multi`.  -> [2H, 2H] m^2."""
    return _safe_inv_spd(fisher_information_multi(ms))[0]


@jax.jit
def crlb_fim_multi(ms: MultiScenario) -> Array:
    """Joint CRLB by autodiff: inverse of :func:`slepian_bangs_multi`.  -> [2H, 2H] m^2."""
    return _safe_inv_spd(slepian_bangs_multi(ms))[0]


@jax.jit
def error_bounds_multi(ms: MultiScenario) -> Array:
    """Per-emitter position error bound sqrt(trace [CRLB]_hh) (2x2 diagonal blocks), m.  -> [H].

    The RMSE bound for each emitter of any unbiased joint estimator (e.g.
    :func:`dpdjax.estimator.estimate_multi`), the other positions and all gains unknown. Closed
    form; +inf for all emitters when the joint information is singular.
    """
    return _block_bounds(fisher_information_multi(ms))


EMITTER_REWARDS = ("mean", "worst")  # how several emitters' bounds make one objective


def combine_bounds(bounds: Array, objective: str = "mean", cap: float | None = None) -> Array:
    """One bound from several emitters' bounds [..., H] m (each capped at ``cap`` first).  -> [...] m.

    "mean": the geometric mean 10^(mean_h log10 B_h), so -log10 of it is the mean per-emitter
    reward -mean_h log10 B_h; "worst": max_h B_h (the reward -max_h log10 B_h). For H = 1 both
    are the bound itself. Minimising either over the geometry is the several-emitter objective
    of the environment and of the geometry baselines (docs/design.md section 6).
    """
    if objective not in EMITTER_REWARDS:
        raise ValueError(f"emitter_reward: must be one of {EMITTER_REWARDS}, got {objective!r}")
    b = bounds if cap is None else jnp.minimum(bounds, cap)
    if objective == "worst":
        return jnp.max(b, axis=-1)
    return 10.0 ** jnp.mean(jnp.log10(b), axis=-1)


@jax.jit
def decoupled_fisher_information(ms: MultiScenario) -> Array:
    """Fisher information of each p_h from its own eq. 12 column u_h alone.  -> [H, 2, 2] 1/m^2.

    u_h(l, j) ~ CN(b_lh gamma_l(p_h)(j), sigma_l^2 / E_hj I_M), independent over (l, j, m)
    (:func:`dpdjax.physics.effective_energy`): the single-emitter model with S_j -> E_hj, so this is
    :func:`fisher_information` with those energies. The per-emitter eq. 14 estimator
    (``estimate_multi(..., n_joint=0)``) attains it; with correlated waveforms it is below the
    joint information (by 1 - rho^2 for well-separated emitters of equal energy).
    """
    e = effective_energy(ms.waveforms)  # [H, J]

    def one(h):
        sc = ms.emitter_scenario(h)
        return fisher_information(sc.replace(waveform=jnp.sqrt(e[h])[:, None].astype(sc.waveform.dtype)))

    return jnp.stack([one(h) for h in range(ms.n_emitters)])


__all__ += ["fisher_information_multi", "station_fisher_multi", "slepian_bangs_multi", "crlb_multi",
            "crlb_fim_multi", "error_bounds_multi", "decoupled_fisher_information"]
