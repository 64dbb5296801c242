"""Other location systems: unknown transmit time (TDOA-like DPD) and bearings only (AOA).

docs/design.md section 4b. A *system* names what the receivers know and therefore which
parameters are nuisance. All three share the geometry, arrays, bins and noise of
:class:`dpdjax.physics.Scenario`; they differ in the signal model:

* ``"dpd"`` — today's model (docs/design.md sections 2-4). Known waveform s(j,k) including its
  transmit time, unknown complex gain per station:

      z_l(j,k) = b_l a_l(p) exp(-i w_j tau_l(p)) s(j,k) + n_l(j,k).

  Delays are absolute (TOA information). Nuisance: b_1..b_L.

* ``"dpd_unknown_t0"`` — the same known waveform shape, but the transmit time t0 (s) is an
  unknown real nuisance parameter:

      z_l(j,k) = b_l a_l(p) exp(-i w_j (tau_l(p) + t0)) s(j,k) + n_l(j,k).

  A common t0 shifts every delay alike, so only delay differences carry information (TDOA-like
  DPD). Nuisance: t0 and b_1..b_L. The data reach the estimator as the eq. 12 statistic u,
  which for this model is ``u_l(j) exp(-i w_j t0)`` (:func:`apply_transmit_time`).

* ``"aoa"`` — bearings only. The waveform is unknown to the receivers and the stations do not
  share raw data or a time reference, so each station's data are processed on their own and
  the joint law is the product of the per-station laws. Modelling choice (stated precisely):
  at station l, snapshot n = (j, k) (N = J K snapshots),

      z_l(n) = a_l(p) x_l(n) + n_l(n),   x_l(n) ~ CN(0, P_l) i.i.d. over n, independent of the noise,

  i.e. the unknown emitted waveform times the unknown channel is a circular Gaussian process of
  unknown power P_l per station (the stochastic, or unconditional, model), and sigma_l^2 is
  known. The scenario supplies the true power as the mean received power of the DPD model,
  P_l = |b_l|^2 S / (J K) (``aoa_power``), so the SNR per element per bin is the same number in
  every system. Nuisance: P_1..P_L. Each station's law is CN(0, R_l) with
  R_l = P_l a_l a_l^H + sigma_l^2 I_M: only the phase across the elements (the direction cosine
  u_l . e_l) depends on p; the bins carry no delay because every snapshot has its own unknown
  phase. Why Gaussian and not deterministic: with an unknown deterministic x_l(n) per snapshot
  the number of nuisance parameters grows with the data, and no estimator attains that
  (deterministic) bound at low SNR; the ML bearing estimator attains the Gaussian one (Stoica &
  Nehorai 1990). The deterministic bound is kept for reference (:func:`aoa_fisher_deterministic`):
  it is larger by the factor (sigma^2 + M P) / (M P), 1.5 at 0 dB per element per bin with M = 2.

Closed forms (derived in docs/design.md section 4b), with eta_l = 2 |b_l|^2 S / sigma_l^2,
A = kappa^2 D2, B2 the rms angular bandwidth squared (:func:`dpdjax.crlb.waveform_constants`):

    dpd:             F = sum_l eta_l [A sin^2(g_l)/r_l^2 e_perp e_perp^T + M B2/c^2 e_l e_l^T]
    dpd_unknown_t0:  F = F_dpd - (sum_l beta_l e_l)(sum_l beta_l e_l)^T / sum_l beta_l,   beta_l = eta_l M B2 / c^2
    aoa:             F = sum_l eta_l (M P_l / (sigma_l^2 + M P_l)) A sin^2(g_l)/r_l^2 e_perp e_perp^T

All are [2, 2] in 1/m^2. :func:`error_bound` is sqrt(trace F^-1) in m, differentiable in the
stations and the emitter, NaN-free (+inf with a zero gradient where F is singular).

References by autodiff (:func:`slepian_bangs`): for dpd and dpd_unknown_t0 the Gaussian Fisher
information of the noise-free mean, 2 Re(J^H W^-1 J), J = ``jax.jacfwd`` of the mean over
(x, y, nuisance), then the Schur complement of the nuisance; for aoa the covariance form
N sum_l tr(R_l^-1 dR_l R_l^-1 dR_l) over (x, y, P_1..P_L), then the Schur complement.

Estimator for unknown t0 (:func:`estimate_unknown_t0`): joint ML over (p, t0), see
:func:`cost_unknown_t0`. Direct estimator for aoa (:func:`estimate_aoa_direct`): ML over p of the
product of the per-station laws, the powers concentrated out (:func:`aoa_log_likelihood`).

For the environment (``EnvConfig.system``, docs/design.md section 6): the aoa sample covariance
drawn from its exact Wishart law (:func:`sample_covariance_aoa`), each station's own noise and
measurements from it (:func:`aoa_noise_estimate`, :func:`aoa_measurements`), and the central
station's warm-started trackers (:func:`track_unknown_t0`, :func:`track_aoa`).
"""

from __future__ import annotations

import functools
from typing import Tuple

import jax
import jax.numpy as jnp

import dpdjax.rng as rng
from dpdjax.crlb import MIN_RANGE, _safe_inv2, _trace_inv2, waveform_constants
from dpdjax.crlb import fisher_information as _dpd_fisher
from dpdjax.estimator import (DEFAULT_N_REFINE, DEFAULT_RESOLUTION, Bounds, _ranges_and_steering,
                              _weighted_statistic, delay_table, grid_points)
from dpdjax.physics import (SPEED_OF_LIGHT, Scenario, direction, element_offsets, mean_signal,
                            wavenumber)

Array = jax.Array

SYSTEMS = ("dpd", "dpd_unknown_t0", "aoa")
"""Location systems: "dpd" (known waveform and transmit time: absolute delays), "dpd_unknown_t0"
(transmit time an unknown nuisance: only delay differences inform, TDOA-like DPD), "aoa"
(bearings only: unknown Gaussian waveform per station, no timing). See the module docstring."""


def check_system(system: str) -> str:
    """Return ``system`` if it is one of :data:`SYSTEMS`, else raise ValueError naming the field."""
    if system not in SYSTEMS:
        raise ValueError(f"system: must be one of {SYSTEMS}, got {system!r}")
    return system


# ---------------------------------------------------------------------------------------
# SIGNAL MODELS
# ---------------------------------------------------------------------------------------
def apply_transmit_time(u: Array, freqs: Array, t0: Array) -> Array:
    """The eq. 12 statistic of the unknown-t0 model: u_l(j) exp(-i w_j t0).

    u [L, J, M] complex from the known-t0 model (e.g. :func:`dpdjax.physics.sample_statistic`);
    freqs [J] Hz; t0 [] s. Exact in distribution: the noise on u is circular, so a unit-modulus
    factor per bin leaves its law unchanged.  -> [L, J, M].
    """
    return u * jnp.exp(-1j * 2 * jnp.pi * freqs * t0)[None, :, None].astype(u.dtype)


def mean_signal_unknown_t0(scenario: Scenario, t0: Array) -> Array:
    """Noise-free b_l a_l exp(-i w_j (tau_l + t0)) s(j,k).  t0 [] s -> [L, J, K, M] complex."""
    shift = jnp.exp(-1j * 2 * jnp.pi * scenario.freqs * t0)
    mu = mean_signal(scenario)
    return mu * shift[None, :, None, None].astype(mu.dtype)


def aoa_power(scenario: Scenario) -> Array:
    """P_l = |b_l|^2 S / (J K): each station's received signal power per element and snapshot.  [L]."""
    s_total, _ = waveform_constants(scenario.waveform, scenario.freqs)
    n = scenario.n_bins * scenario.n_snapshots
    return (jnp.real(scenario.gains) ** 2 + jnp.imag(scenario.gains) ** 2) * s_total / n


def steering(scenario: Scenario, point: Array) -> Array:
    """a_l(point)[m] = exp(i kappa d_m u_l . e_l(point)) for all stations.  point [2] -> [L, M]."""
    r, e = jax.vmap(direction, in_axes=(0, None))(scenario.stations, point)
    axis = jnp.stack([jnp.cos(scenario.array_angles), jnp.sin(scenario.array_angles)], -1)
    cos_t = jnp.sum(axis * e, -1)
    d = jnp.asarray(element_offsets(scenario.n_elements, scenario.carrier_hz), dtype=r.dtype)
    return jnp.exp(1j * wavenumber(scenario.carrier_hz) * cos_t[:, None] * d[None, :])


def aoa_covariance(scenario: Scenario) -> Array:
    """R_l = P_l a_l a_l^H + sigma_l^2 I_M, the aoa model's per-station covariance.  -> [L, M, M]."""
    a = steering(scenario, scenario.emitter)
    p = aoa_power(scenario).astype(jnp.real(a).dtype)
    eye = jnp.eye(scenario.n_elements, dtype=a.dtype)
    return (p[:, None, None] * a[:, :, None] * jnp.conj(a)[:, None, :]
            + scenario.noise_var[:, None, None].astype(a.dtype) * eye)


def synthesize_aoa(key: Array, scenario: Scenario) -> Array:
    """Draw the aoa model's data: z_l(n) = a_l(p) x_l(n) + n_l(n), n = 1..J K.  -> [L, J K, M].

    x_l(n) ~ CN(0, P_l) (:func:`aoa_power`), noise CN(0, sigma_l^2 I_M), all independent.
    """
    L, M = scenario.n_stations, scenario.n_elements
    n = scenario.n_bins * scenario.n_snapshots
    a = steering(scenario, scenario.emitter)  # [L, M]
    real = jnp.real(a).dtype
    ks = jax.random.split(key, 4)
    cn = lambda k1, k2, shape: (rng.normal(k1, shape, real) + 1j * rng.normal(k2, shape, real)) / jnp.sqrt(2.0)
    x = jnp.sqrt(aoa_power(scenario).astype(real))[:, None] * cn(ks[0], ks[1], (L, n))
    noise = jnp.sqrt(scenario.noise_var.astype(real))[:, None, None] * cn(ks[2], ks[3], (L, n, M))
    return x[:, :, None] * a[:, None, :] + noise


# ---------------------------------------------------------------------------------------
# CLOSED-FORM FISHER INFORMATION
# ---------------------------------------------------------------------------------------
def _station_geometry(scenario: Scenario) -> Tuple[Array, Array, Array, Array]:
    """Per station: eta_l = 2|b|^2 S / sigma^2 [L], bearing factor A sin^2(g)/r^2 [L] (1/m^2),
    unit vectors e [L, 2] (station -> emitter) and e_perp [L, 2]."""
    s_total, _ = waveform_constants(scenario.waveform, scenario.freqs)
    r, e = jax.vmap(direction, in_axes=(0, None))(scenario.stations, scenario.emitter)
    r = jnp.maximum(r, MIN_RANGE)
    e_perp = jnp.stack([-e[:, 1], e[:, 0]], -1)
    axis = jnp.stack([jnp.cos(scenario.array_angles), jnp.sin(scenario.array_angles)], -1)
    sin_g = jnp.sum(axis * e_perp, -1)
    d = element_offsets(scenario.n_elements, scenario.carrier_hz)
    a_const = wavenumber(scenario.carrier_hz) ** 2 * float((d ** 2).sum())
    eta = 2 * (jnp.real(scenario.gains) ** 2 + jnp.imag(scenario.gains) ** 2) * s_total / scenario.noise_var
    return eta, a_const * sin_g ** 2 / r ** 2, e, e_perp


def fisher_unknown_t0_joint(scenario: Scenario) -> Array:
    """Closed-form information on (x, y, c t0), gains concentrated out.  -> [3, 3] (1/m^2).

    The transmit time enters in range units (c t0, m) so that all three are commensurate.
    Per station, with beta_l = eta_l M B2 / c^2, the t0 phase gradient -w_j has the same
    deviation from its S-weighted mean as c times the range part, so
    F_pp = F_dpd, F_p,ct0 = sum_l beta_l e_l, F_ct0,ct0 = sum_l beta_l.
    """
    _, b2 = waveform_constants(scenario.waveform, scenario.freqs)
    eta, _, e, _ = _station_geometry(scenario)
    beta = eta * scenario.n_elements * b2 / SPEED_OF_LIGHT ** 2
    f_pp = _dpd_fisher(scenario)
    f_pt = jnp.sum(beta[:, None] * e, 0)
    f_tt = jnp.sum(beta)
    top = jnp.concatenate([f_pp, f_pt[:, None]], 1)
    bottom = jnp.concatenate([f_pt, f_tt[None]])[None]
    return jnp.concatenate([top, bottom], 0)


def fisher_unknown_t0(scenario: Scenario) -> Array:
    """Position information with t0 and the gains as nuisance (closed form).  -> [2, 2] 1/m^2.

    The Schur complement of :func:`fisher_unknown_t0_joint`:
    F = F_dpd - (sum beta_l e_l)(sum beta_l e_l)^T / sum beta_l, i.e. the range (TOA) terms
    sum beta_l e_l e_l^T are replaced by their beta-weighted covariance (TDOA information).
    """
    f = fisher_unknown_t0_joint(scenario)
    f_tt = f[2, 2]
    ok = f_tt > 0
    return f[:2, :2] - jnp.outer(f[:2, 2], f[:2, 2]) / jnp.where(ok, f_tt, 1.0) * ok


def fisher_aoa(scenario: Scenario) -> Array:
    """Bearing-only information of the Gaussian aoa model (closed form).  -> [2, 2] 1/m^2.

    F = sum_l eta_l (M P_l / (sigma_l^2 + M P_l)) A sin^2(g_l) / r_l^2 e_perp e_perp^T.
    """
    eta, bear, _, e_perp = _station_geometry(scenario)
    mp = scenario.n_elements * aoa_power(scenario)
    w = eta * mp / (scenario.noise_var + mp) * bear
    return jnp.sum(w[:, None, None] * e_perp[:, :, None] * e_perp[:, None, :], 0)


def aoa_fisher_deterministic(scenario: Scenario) -> Array:
    """Bearing-only information with an unknown deterministic amplitude per station and snapshot.

    F = sum_l eta_l A sin^2(g_l) / r_l^2 e_perp e_perp^T (the bearing term of dpd): the
    derivative of the steering vector is orthogonal to it (sum_m d_m = 0), so concentrating the
    amplitudes removes nothing. Not attained at low SNR (see the module docstring).  [2, 2].
    """
    eta, bear, _, e_perp = _station_geometry(scenario)
    w = eta * bear
    return jnp.sum(w[:, None, None] * e_perp[:, :, None] * e_perp[:, None, :], 0)


@functools.partial(jax.jit, static_argnames=("system",))
def fisher_information(scenario: Scenario, system: str = "dpd") -> Array:
    """Closed-form Fisher information on the emitter position for ``system``.  -> [2, 2] 1/m^2.

    "dpd" is :func:`dpdjax.crlb.fisher_information`; see the module docstring for the others.
    """
    check_system(system)
    if system == "dpd":
        return _dpd_fisher(scenario)
    if system == "dpd_unknown_t0":
        return fisher_unknown_t0(scenario)
    return fisher_aoa(scenario)


@functools.partial(jax.jit, static_argnames=("system",))
def crlb(scenario: Scenario, system: str = "dpd") -> Array:
    """CRLB on the position for ``system``: the inverse of :func:`fisher_information`.  [2, 2] m^2."""
    return _safe_inv2(fisher_information(scenario, system))


@functools.partial(jax.jit, static_argnames=("system",))
def error_bound(scenario: Scenario, system: str = "dpd") -> Array:
    """Position error bound sqrt(trace CRLB) in m for ``system``.  -> [].

    Closed form, O(L), differentiable in stations and emitter; +inf with a zero gradient where
    the information is singular (e.g. aoa with all stations on one line through the emitter),
    never NaN. For "dpd" it equals :func:`dpdjax.crlb.error_bound`.
    """
    t = _trace_inv2(fisher_information(scenario, system))
    finite = jnp.isfinite(t)
    return jnp.where(finite, jnp.sqrt(jnp.where(finite, t, 1.0)), jnp.inf)


# ---------------------------------------------------------------------------------------
# AUTODIFF SLEPIAN-BANGS REFERENCES
# ---------------------------------------------------------------------------------------
def _schur(fim: Array, n_keep: int) -> Array:
    """F_kk - F_kn F_nn^-1 F_nk for the first ``n_keep`` parameters."""
    f_pp, f_pn, f_nn = fim[:n_keep, :n_keep], fim[:n_keep, n_keep:], fim[n_keep:, n_keep:]
    return f_pp - f_pn @ jnp.linalg.solve(f_nn, f_pn.T)


def _mean_fim(mean_of, theta: Array, noise_var: Array) -> Array:
    """2 Re(J^H W^-1 J) for a mean [L, ...] complex, W = diag(noise_var) per station."""
    jac = jax.jacfwd(mean_of)(theta)  # [L, ..., P]
    n_p = theta.shape[0]
    w_inv = (1.0 / noise_var).reshape((-1,) + (1,) * (jac.ndim - 1))
    return 2 * jnp.real(jnp.conj(jac.reshape(-1, n_p)).T @ (w_inv * jac).reshape(-1, n_p))


@functools.partial(jax.jit, static_argnames=("system",))
def slepian_bangs(scenario: Scenario, system: str = "dpd", t0: float = 0.0) -> Array:
    """Position information by autodiff on each system's own signal model.  -> [2, 2] 1/m^2.

    * "dpd": mean b_l a_l exp(-i w_j tau_l) s over theta = (x, y, Re b, Im b).
    * "dpd_unknown_t0": mean times exp(-i w_j t0) over theta = (x, y, c t0, Re b, Im b),
      evaluated at transmit time ``t0`` (s; the information does not depend on it).
    * "aoa": covariance form N sum_l tr(R_l^-1 dR_l R_l^-1 dR_l), N = J K, over
      theta = (x, y, P_1..P_L) with R_l = P_l a_l a_l^H + sigma_l^2 I (:func:`aoa_covariance`).

    The nuisance (everything after x, y) is removed by the Schur complement. It shares no code
    with the closed forms beyond the signal model.
    """
    check_system(system)
    L = scenario.n_stations
    gains = scenario.gains
    if system == "aoa":
        def cov_of(theta):
            sc = scenario.replace(emitter=theta[:2])
            a = steering(sc, sc.emitter)
            eye = jnp.eye(sc.n_elements, dtype=a.dtype)
            return (theta[2:, None, None] * a[:, :, None] * jnp.conj(a)[:, None, :]
                    + sc.noise_var[:, None, None].astype(a.dtype) * eye)

        theta = jnp.concatenate([scenario.emitter, aoa_power(scenario).astype(scenario.emitter.dtype)])
        r = cov_of(theta)  # [L, M, M]
        dr = jax.jacfwd(cov_of)(theta)  # [L, M, M, P]
        rinv_dr = jnp.einsum("lab,lbcp->lacp", jnp.linalg.inv(r), dr)
        fim = jnp.real(jnp.einsum("labp,lbaq->pq", rinv_dr, rinv_dr))
        fim = scenario.n_bins * scenario.n_snapshots * fim
        return _schur(fim, 2)

    offset = 0 if system == "dpd" else 1

    def mean_of(theta):
        b = theta[2 + offset:2 + offset + L] + 1j * theta[2 + offset + L:]
        sc = scenario.replace(emitter=theta[:2], gains=b.astype(gains.dtype))
        if system == "dpd":
            return mean_signal(sc)
        return mean_signal_unknown_t0(sc, theta[2] / SPEED_OF_LIGHT)

    extra = [] if system == "dpd" else [jnp.asarray([SPEED_OF_LIGHT * t0], scenario.emitter.dtype)]
    theta = jnp.concatenate([scenario.emitter] + extra + [jnp.real(gains), jnp.imag(gains)])
    return _schur(_mean_fim(mean_of, theta, scenario.noise_var), 2)


@jax.jit
def slepian_bangs_aoa_deterministic(scenario: Scenario) -> Array:
    """Autodiff reference for :func:`aoa_fisher_deterministic`.  -> [2, 2] 1/m^2.

    Mean a_l(p) x_l(n) with x_l(n) = b_l exp(-i w_j tau_l) s(j,k) (n = (j, k)) taken as free
    complex nuisance: theta = (x, y, Re x, Im x) with 2 L J K nuisance entries (small scenes only).
    """
    L, J, K = scenario.n_stations, scenario.n_bins, scenario.n_snapshots
    amp = jnp.einsum("ljkm->ljk", mean_signal(scenario)[..., :1]) / steering(scenario, scenario.emitter)[:, None, None, 0]
    amp = amp.reshape(L, J * K)
    n_amp = L * J * K

    def mean_of(theta):
        a = steering(scenario, theta[:2])  # [L, M]
        x = (theta[2:2 + n_amp] + 1j * theta[2 + n_amp:]).reshape(L, J * K)
        return x[:, :, None] * a[:, None, :]

    theta = jnp.concatenate([scenario.emitter, jnp.real(amp).ravel(), jnp.imag(amp).ravel()])
    return _schur(_mean_fim(mean_of, theta, scenario.noise_var), 2)


# ---------------------------------------------------------------------------------------
# DPD WITH UNKNOWN TRANSMIT TIME: COST AND ESTIMATOR
# ---------------------------------------------------------------------------------------
# The log-likelihood of the unknown-t0 model, concentrated over the gains exactly as eq. 14, is
#     C(p, t0) = sum_l sigma_l^-2 | sum_j S_j exp(+i w_j (tau_l(p) + t0)) a_l(p)^H u_l(j) |^2,
# i.e. eq. 14 with every delay shifted by the same t0: the t0 dependence is the phase ramp
# exp(+i w_j t0) common to all stations. The ML estimate maximises C jointly; for each p the
# best t0 is where the stations' delay profiles, each read at tau_l(p) + t0, add up most.
# With uniform bins each station's profile is one FFT delay table (estimator.delay_table) and
# C(p, t0) for all t0 on the table's grid is a gather from it.


def cost_unknown_t0(u: Array, scenario: Scenario, points: Array, t0: Array) -> Array:
    """C(p, t0) by the exact sum, for points [G, 2] m and transmit times t0 [G] s.  -> [G].

    Uses the scenario's stations, axes, freqs, waveform and noise_var; never emitter or gains.
    """
    y = _weighted_statistic(u, scenario)  # [L, J, M]
    r, steer_conj = _ranges_and_steering(scenario, points)  # [G, L], [G, L, M]
    delay = r / SPEED_OF_LIGHT + t0[:, None]
    phase = jnp.exp(1j * 2 * jnp.pi * delay[..., None] * scenario.freqs)  # [G, L, J]
    beam = jnp.sum(phase * jnp.einsum("glm,ljm->glj", steer_conj, y), -1)
    return jnp.sum(jnp.real(beam) ** 2 + jnp.imag(beam) ** 2, -1)


def profile_cost_unknown_t0(u: Array, scenario: Scenario, points: Array, *, oversample: int = 16,
                            t0_stride: int = 4, batch_size: int = 1024) -> Tuple[Array, Array]:
    """max over a t0 grid of C(p, t0) at points [G, 2], from the FFT delay tables.

    The table has N = oversample J samples over one delay period 1/df; t0 runs over every
    ``t0_stride``-th sample (for the defaults 128 values, c/(N df) t0_stride = 117 m of range
    apart, a quarter of the range mainlobe). Linear interpolation as in eq. 14's FFT path.
    Needs uniform bins. Returns (max cost [G], the maximising t0 [G] s).
    """
    y = _weighted_statistic(u, scenario)
    table = delay_table(y, oversample)  # [L, N, M]
    L, n, M = table.shape
    df = scenario.freqs[1] - scenario.freqs[0]
    shifts = jnp.arange(0, n, t0_stride)  # [T]
    lidx = jnp.arange(L)[None, :, None]

    def chunk(pts):
        r, steer_conj = _ranges_and_steering(scenario, pts)  # [B, L], [B, L, M]
        x = jnp.mod(r / SPEED_OF_LIGHT * df * n, n)
        i0 = jnp.floor(x).astype(jnp.int32)
        frac = (x - i0)[..., None, None]  # [B, L, 1, 1]
        j0 = jnp.mod(i0[..., None] + shifts, n)  # [B, L, T]
        j1 = jnp.mod(j0 + 1, n)
        h = (1 - frac) * table[lidx, j0] + frac * table[lidx, j1]  # [B, L, T, M]
        beam = jnp.einsum("blm,bltm->blt", steer_conj, h)
        c = jnp.sum(jnp.real(beam) ** 2 + jnp.imag(beam) ** 2, 1)  # [B, T]
        best = jnp.argmax(c, -1)
        return jnp.max(c, -1), shifts[best] / (n * df)

    return _batched(chunk, points, min(batch_size, points.shape[0]))


def _batched(fn, points: Array, batch_size: int):
    """Apply fn to points [G, 2] in chunks of ``batch_size`` (padding the last), concatenated."""
    g = points.shape[0]
    nb = -(-g // batch_size)
    pad = nb * batch_size - g
    pts = jnp.concatenate([points, jnp.repeat(points[-1:], pad, 0)], 0).reshape(nb, batch_size, 2)
    out = jax.lax.map(fn, pts)
    return tuple(o.reshape(-1)[:g] for o in out)


def _trust_newton(f, theta0: Array, radius: float, n_iter: int, lo: Array, hi: Array) -> Array:
    """Minimise f from theta0 [n] by trust-region Newton (as dpdjax.estimator.refine, n-D).

    Newton step when the Hessian is positive definite, else a normalised gradient step of the
    trust length; clipped to the radius and to [lo, hi]; kept only if f does not increase
    (radius x2, capped at 4x its start), else radius / 4.
    """
    grad_fn, hess_fn = jax.grad(f), jax.hessian(f)
    radius = jnp.asarray(radius, theta0.dtype)
    tiny = jnp.finfo(theta0.dtype).tiny

    def body(_, carry):
        th, fth, rad = carry
        g, h = grad_fn(th), hess_fn(th)
        h = (h + h.T) / 2
        pd = jnp.min(jnp.linalg.eigvalsh(h)) > 0
        h_safe = jnp.where(pd, h, jnp.eye(th.shape[0], dtype=h.dtype))
        newton = -jnp.linalg.solve(h_safe, g)
        gnorm = jnp.sqrt(jnp.sum(g * g)) + tiny
        step = jnp.where(pd, newton, -g / gnorm * rad)
        snorm = jnp.sqrt(jnp.sum(step * step)) + tiny
        th_new = jnp.clip(th + step * jnp.minimum(1.0, rad / snorm), lo, hi)
        f_new = f(th_new)
        accept = f_new <= fth
        return (jnp.where(accept, th_new, th), jnp.where(accept, f_new, fth),
                jnp.where(accept, jnp.minimum(2 * rad, 4 * radius), rad / 4))

    th, _, _ = jax.lax.fori_loop(0, n_iter, body, (theta0, f(theta0), radius))
    return th


def _local_maxima(cost: Array, shape: Tuple[int, int]) -> Array:
    """cost [nx*ny] on a grid -> the same with -inf where a point is not a 3x3 local maximum."""
    c = cost.reshape(shape)
    pad = jnp.pad(c, 1, constant_values=-jnp.inf)
    nx, ny = shape
    is_max = jnp.ones(shape, bool)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            if dx or dy:
                is_max &= c >= pad[1 + dx:1 + dx + nx, 1 + dy:1 + dy + ny]
    return jnp.where(is_max, c, -jnp.inf).reshape(-1)


@functools.partial(jax.jit, static_argnames=("bounds", "resolution", "n_refine", "n_candidates", "t0_stride"))
def estimate_unknown_t0(u: Array, scenario: Scenario, *, bounds: Bounds, resolution: float = DEFAULT_RESOLUTION,
                        n_refine: int = DEFAULT_N_REFINE, n_candidates: int = 4,
                        t0_stride: int = 4) -> Tuple[Array, Array]:
    """Joint ML (p, t0) of the unknown-t0 model from the statistic u [L, J, M].  -> ([2] m, [] s).

    1. For every point of a regular grid over ``bounds`` (spacing ``resolution``), the best t0
       on the delay-table grid (:func:`profile_cost_unknown_t0`).
    2. The ``n_candidates`` best 3x3 local maxima of that profile map are each refined by
       trust-region Newton on -log C(p, t0) over (x, y, c t0) (all in m, exact sum).
    3. The refined candidate with the largest C wins.

    t0 is identified modulo the delay period 1/df (returned in [0, 1/df) up to the last Newton
    steps). Never reads ``scenario.emitter`` or ``scenario.gains``.
    """
    dtype = jnp.real(u).dtype
    pts, shape = grid_points(bounds, resolution)
    pts = pts.astype(dtype)
    prof, t0s = profile_cost_unknown_t0(u, scenario, pts, t0_stride=t0_stride)
    k = min(n_candidates, pts.shape[0])
    _, idx = jax.lax.top_k(_local_maxima(prof, shape), k)
    neg_log = lambda th: -jnp.log(cost_unknown_t0(u, scenario, th[None, :2], th[None, 2] / SPEED_OF_LIGHT)[0]
                                  + jnp.finfo(dtype).tiny)
    big = jnp.asarray(jnp.finfo(dtype).max, dtype)
    lo = jnp.array([bounds[0][0], bounds[1][0], -big], dtype)
    hi = jnp.array([bounds[0][1], bounds[1][1], big], dtype)
    theta0 = jnp.concatenate([pts[idx], (SPEED_OF_LIGHT * t0s[idx])[:, None]], 1)  # [k, 3]
    refined = jax.vmap(lambda th: _trust_newton(neg_log, th, resolution, n_refine, lo, hi))(theta0)
    best = jnp.argmin(jax.vmap(neg_log)(refined))
    th = refined[best]
    return th[:2], th[2] / SPEED_OF_LIGHT


# ---------------------------------------------------------------------------------------
# AOA: DIRECT (SINGLE-STEP) ML ESTIMATOR
# ---------------------------------------------------------------------------------------
# The aoa model's law is the product of the per-station laws CN(0, R_l), R_l = P_l a_l a_l^H
# + sigma_l^2 I. With the sample covariance Rhat_l = sum_n z_l(n) z_l(n)^H / N and
# g_l(p) = a_l(p)^H Rhat_l a_l(p), the log-likelihood of one station is, up to constants,
#     -N [log(sigma^2 + M P) - P g / (sigma^2 (sigma^2 + M P))];
# maximising over P >= 0 gives sigma^2 + M Phat = g / M where that exceeds sigma^2 (else Phat = 0),
# and the concentrated log-likelihood relative to P = 0 is N h(t_l), t_l = g_l / (M sigma_l^2),
#     h(t) = t - 1 - log t for t > 1,  0 otherwise
# (continuously differentiable: h(1) = h'(1) = 0). The direct ML position maximises
# sum_l N h(t_l(p)): every station's beam power read at the bearing p implies, weighted by the
# evidence that the station sees the source at all. Two-step triangulation instead decides each
# station's bearing first (dpdjax.two_step.estimate_aoa_two_step).


def aoa_log_likelihood(cov: Array, scenario: Scenario, points: Array) -> Array:
    """Concentrated aoa log-likelihood sum_l N h(t_l(p)) at points [G, 2] m.  -> [G].

    cov [L, M, M]: the sample covariances sum_n z_l(n) z_l(n)^H / N of the snapshots (N = J K).
    See the comment above for h and t. Uses stations, axes, noise_var and the array constants;
    never emitter or gains.
    """
    a = jax.vmap(lambda p: steering(scenario, p))(points)  # [G, L, M]
    g = jnp.real(jnp.einsum("glm,lmn,gln->gl", jnp.conj(a), cov.astype(a.dtype), a))
    t = g / (scenario.n_elements * scenario.noise_var.astype(g.dtype))
    above = t > 1
    t_safe = jnp.where(above, t, 1.0)
    h = jnp.where(above, t_safe - 1 - jnp.log(t_safe), 0.0)
    return scenario.n_bins * scenario.n_snapshots * jnp.sum(h, -1)


def sample_covariance_aoa(key: Array, scenario: Scenario) -> Array:
    """Draw the aoa model's sample covariances Rhat_l = sum_n z_l(n) z_l(n)^H / N, N = J K, from
    their exact law.  -> [L, M, M] complex.

    Equivalent in distribution to the sample covariance of :func:`synthesize_aoa`'s snapshots,
    at O(L M^2) random numbers instead of O(L J K M): N Rhat_l is complex Wishart CW_M(N, R_l),
    drawn by the Bartlett decomposition N Rhat_l = C_l A_l A_l^H C_l^H with R_l = C_l C_l^H
    (Cholesky, :func:`aoa_covariance`) and A_l lower triangular, |A_l[i, i]|^2 ~ Gamma(N - i, 1)
    (i = 0..M-1, real positive diagonal) and A_l[i, k] ~ CN(0, 1) below it. Needs N >= M.
    """
    L, M = scenario.n_stations, scenario.n_elements
    n = scenario.n_bins * scenario.n_snapshots
    if n < M:
        raise ValueError(f"n_snapshots: the aoa model needs n_bins * n_snapshots >= n_elements = {M}, got {n}")
    r = aoa_covariance(scenario)
    real = jnp.real(r).dtype
    chol = jnp.linalg.cholesky(r)
    k_diag, k_re, k_im = jax.random.split(key, 3)
    shape = jnp.asarray(n - jnp.arange(M), real)
    diag = jnp.sqrt(jax.random.gamma(k_diag, jnp.broadcast_to(shape, (L, M)), dtype=real))
    below = jnp.tril(jnp.ones((M, M), bool), -1)
    off = (rng.normal(k_re, (L, M, M), real) + 1j * rng.normal(k_im, (L, M, M), real)) / jnp.sqrt(2.0)
    a = jnp.where(below, off, 0.0) + diag[:, :, None] * jnp.eye(M, dtype=real)
    ca = jnp.einsum("lij,ljk->lik", chol, a.astype(chol.dtype))
    return jnp.einsum("lik,ljk->lij", ca, jnp.conj(ca)) / n


def aoa_noise_estimate(cov: Array) -> Array:
    """Each station's noise power from its own sample covariance [L, M, M]: the mean of its
    M - 1 smallest eigenvalues (the noise subspace of R_l = P a a^H + sigma^2 I).  -> [L].

    Consistent as N grows; biased low at finite N (about 1/sqrt(N) relative for M = 2). Needs
    M >= 2 (a single element cannot tell signal from noise without a waveform)."""
    m = cov.shape[-1]
    if m < 2:
        raise ValueError("n_elements: the aoa system needs arrays of >= 2 elements")
    return jnp.mean(jnp.linalg.eigvalsh(cov)[..., :m - 1], -1)


def aoa_measurements(cov: Array, noise_hat: Array, scenario: Scenario) -> Tuple[Array, Array]:
    """What each aoa station measures of itself from its sample covariance [L, M, M]: the
    received SNR per element per snapshot (max(tr Rhat / M - sigma_hat^2, 0) / sigma_hat^2) and
    the direction cosine (phase interferometry over adjacent elements, as
    :func:`dpdjax.estimator.bearing_cosine`).  -> (snr [L], cos_theta [L])."""
    m = cov.shape[-1]
    power = jnp.real(jnp.trace(cov, axis1=-2, axis2=-1)) / m - noise_hat
    snr = jnp.maximum(power, 0.0) / noise_hat
    lag = jnp.sum(jnp.diagonal(cov, offset=-1, axis1=-2, axis2=-1), -1)  # sum_m Rhat[m+1, m]
    d = element_offsets(2, scenario.carrier_hz)
    cos_t = jnp.angle(lag) / (wavenumber(scenario.carrier_hz) * float(d[1] - d[0]))
    return snr, jnp.clip(cos_t, -1.0, 1.0)


@functools.partial(jax.jit, static_argnames=("bounds", "resolution", "n_refine", "n_candidates"))
def estimate_aoa_from_covariance(cov: Array, scenario: Scenario, *, bounds: Bounds,
                                 resolution: float = DEFAULT_RESOLUTION, n_refine: int = DEFAULT_N_REFINE,
                                 n_candidates: int = 4) -> Array:
    """:func:`estimate_aoa_direct` from the sample covariances [L, M, M] (its sufficient statistic).  -> [2] m."""
    dtype = jnp.real(cov).dtype
    pts, shape = grid_points(bounds, resolution)
    pts = pts.astype(dtype)
    ll = aoa_log_likelihood(cov, scenario, pts)
    k = min(n_candidates, pts.shape[0])
    _, idx = jax.lax.top_k(_local_maxima(ll, shape), k)
    neg = lambda p: -aoa_log_likelihood(cov, scenario, p[None])[0]
    lo = jnp.array([bounds[0][0], bounds[1][0]], dtype)
    hi = jnp.array([bounds[0][1], bounds[1][1]], dtype)
    refined = jax.vmap(lambda p: _trust_newton(neg, p, resolution, n_refine, lo, hi))(pts[idx])
    return refined[jnp.argmin(jax.vmap(neg)(refined))]


@functools.partial(jax.jit, static_argnames=("bounds", "resolution", "n_refine", "n_candidates"))
def estimate_aoa_direct(z: Array, scenario: Scenario, *, bounds: Bounds, resolution: float = DEFAULT_RESOLUTION,
                        n_refine: int = DEFAULT_N_REFINE, n_candidates: int = 4) -> Array:
    """Direct (single-step) ML position of the aoa model from snapshots z [L, N, M].  -> [2] m.

    1. :func:`aoa_log_likelihood` on a regular grid over ``bounds`` (spacing ``resolution``).
    2. The ``n_candidates`` best 3x3 local maxima are each refined by trust-region Newton on
       the negative log-likelihood (clipped to ``bounds``).
    3. The refined candidate with the largest likelihood wins.

    Never reads ``scenario.emitter`` or ``scenario.gains`` (the powers are concentrated out).
    """
    cov = jnp.einsum("lnm,lnk->lmk", z, jnp.conj(z)) / z.shape[1]
    return estimate_aoa_from_covariance(cov, scenario, bounds=bounds, resolution=resolution, n_refine=n_refine,
                                        n_candidates=n_candidates)


# ---------------------------------------------------------------------------------------
# WARM-STARTED TRACKERS (the environment's central station, one step at a time)
# ---------------------------------------------------------------------------------------
def track_unknown_t0(u: Array, scenario: Scenario, p0: Array, *, bounds: Bounds, n_iter: int,
                     radius: float = 200.0) -> Array:
    """Warm-started joint ML for unknown t0: from the last position p0 [2] m, the best t0 at p0 on
    the full delay-table grid (:func:`profile_cost_unknown_t0`, stride 1), then ``n_iter``
    trust-region Newton steps on -log C(p, t0) over (x, y, c t0).  -> [2] m.

    The transmit time is re-estimated from scratch at every call, so it may differ from one
    interception to the next. Never reads ``scenario.emitter`` or ``scenario.gains``."""
    dtype = jnp.real(u).dtype
    _, t0 = profile_cost_unknown_t0(u, scenario, p0[None], t0_stride=1)
    neg_log = lambda th: -jnp.log(cost_unknown_t0(u, scenario, th[None, :2], th[None, 2] / SPEED_OF_LIGHT)[0]
                                  + jnp.finfo(dtype).tiny)
    big = jnp.asarray(jnp.finfo(dtype).max, dtype)
    lo = jnp.array([bounds[0][0], bounds[1][0], -big], dtype)
    hi = jnp.array([bounds[0][1], bounds[1][1], big], dtype)
    theta0 = jnp.concatenate([p0, SPEED_OF_LIGHT * t0.astype(dtype)])
    return _trust_newton(neg_log, theta0, radius, n_iter, lo, hi)[:2]


def track_aoa(cov: Array, scenario: Scenario, p0: Array, *, bounds: Bounds, n_iter: int,
              radius: float = 200.0) -> Array:
    """Warm-started direct aoa ML: ``n_iter`` trust-region Newton steps on the negative
    :func:`aoa_log_likelihood` from p0 [2] m, clipped to ``bounds``.  -> [2] m."""
    dtype = p0.dtype
    neg = lambda p: -aoa_log_likelihood(cov, scenario, p[None])[0]
    lo = jnp.array([bounds[0][0], bounds[1][0]], dtype)
    hi = jnp.array([bounds[0][1], bounds[1][1]], dtype)
    return _trust_newton(neg, p0, radius, n_iter, lo, hi)



__all__ = ["SYSTEMS", "check_system", "apply_transmit_time", "mean_signal_unknown_t0", "aoa_power", "steering",
           "aoa_covariance", "synthesize_aoa", "fisher_unknown_t0_joint", "fisher_unknown_t0", "fisher_aoa",
           "aoa_fisher_deterministic", "fisher_information", "crlb", "error_bound", "slepian_bangs",
           "slepian_bangs_aoa_deterministic", "cost_unknown_t0", "profile_cost_unknown_t0",
           "estimate_unknown_t0", "aoa_log_likelihood", "estimate_aoa_direct",
           "sample_covariance_aoa", "aoa_noise_estimate", "aoa_measurements", "estimate_aoa_from_covariance",
           "track_unknown_t0", "track_aoa"]
