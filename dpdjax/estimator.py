"""Direct position determination (DPD): the corrected eq. 12-14 estimator and its RMSE (eq. 28).

With S_j = sum_k |s(j,k)|^2, the least-squares estimate of b_l g_l(j) (eq. 12, corrected) is

    u_l(j) = sum_k conj(s(j,k)) z_l(j,k) / S_j                                   [L, J, M]

and the maximum-likelihood position, with the unknown gains b_l concentrated out, maximises

    C(p) = sum_l sigma_l^-2 | sum_j S_j exp(+i w_j tau_l(p)) a_l(p)^H u_l(j) |^2   (eq. 14).

:func:`estimate` searches C on a coarse grid over the bounds, then refines the best cell with
trust-region Newton steps on log C (its Hessian is cheap: p is 2-D), which reaches sub-grid,
CRLB-level accuracy. Everything is jittable and vmappable over realisations.

Several emitters (section "SEVERAL EMITTERS"; docs/design.md section 3): eq. 12 with the H x H
Z_vv(j)^-1 (:func:`dpd_statistic_multi`), eq. 14 per emitter from its own column u_h, searched
over the whole map and vmapped over h, then a joint ML refinement (:func:`estimate_multi`).
"""

from __future__ import annotations

import functools
import math
from typing import Tuple

import jax
import jax.numpy as jnp

from dpdjax.physics import SPEED_OF_LIGHT, Scenario, element_offsets, synthesize, wavenumber
from dpdjax.physics import MultiScenario, effective_energy, synthesize_multi, waveform_gram
from dpdjax.fastmath import check_trig, phase_factor
from dpdjax.fusion import materialized

Array = jax.Array
Bounds = Tuple[Tuple[float, float], Tuple[float, float]]

DEFAULT_RESOLUTION = 100.0  # m; a quarter of the default range mainlobe c / (J df) = 468 m
DEFAULT_N_REFINE = 10
DERIVATIVES = ("autodiff", "closed_form", "horner")  # how refine computes the Newton step's gradient and Hessian


def dpd_statistic(z: Array, scenario: Scenario) -> Array:
    """u_l(j) = sum_k conj(s(j,k)) z_l(j,k) / S_j (corrected eq. 12).  z [L,J,K,M] -> [L,J,M]."""
    s = scenario.waveform
    energy = jnp.sum(jnp.abs(s) ** 2, axis=-1)  # S_j [J]
    return jnp.einsum("jk,ljkm->ljm", jnp.conj(s), z) / energy[None, :, None]


def noise_estimate(z: Array, scenario: Scenario) -> Array:
    """Per-station noise variance from the least-squares residual of eq. 12.  [L].

    sigma_hat_l^2 = sum_jkm |z_l(j,k) - s(j,k) u_l(j)|^2 / ((K-1) J M): unbiased, computed
    from the data alone (needs K >= 2).
    """
    u = dpd_statistic(z, scenario)
    resid = z - scenario.waveform[None, :, :, None] * u[:, :, None, :]
    K = scenario.n_snapshots
    dof = max(K - 1, 1) * scenario.n_bins * scenario.n_elements
    return jnp.sum(jnp.abs(resid) ** 2, axis=(1, 2, 3)) / dof


def bearing_cosine(u: Array, scenario: Scenario) -> Array:
    """Each station's own direction-cosine estimate cos(theta_l) from its statistic.  [L].

    Phase interferometry across adjacent elements: R_l = sum_j sum_m u_l(j,m+1) conj(u_l(j,m))
    has phase kappa (d_{m+1} - d_m) cos(theta) = pi cos(theta) for a half-wavelength ULA, so
    cos(theta_hat) = arg(R_l) / pi: unambiguous, O(JM), and the ML estimate for M = 2. A ULA
    measures only cos(theta), the angle between its axis and the incoming direction (front/back
    ambiguous). Returns 0 for a single-element array.
    """
    if scenario.n_elements < 2:
        return jnp.zeros(u.shape[0], jnp.real(u).dtype)
    r = jnp.sum(u[:, :, 1:] * jnp.conj(u[:, :, :-1]), axis=(1, 2))
    spacing = float(element_offsets(2, scenario.carrier_hz)[1] - element_offsets(2, scenario.carrier_hz)[0])
    cos_t = jnp.angle(r) / (wavenumber(scenario.carrier_hz) * spacing)
    return jnp.clip(cos_t, -1.0, 1.0)


def _weighted_statistic(u: Array, scenario: Scenario) -> Array:
    """S_j u_l(j) / sigma_l: the data term of eq. 14 with the noise weights folded in.  [L,J,M]."""
    energy = jnp.sum(jnp.abs(scenario.waveform) ** 2, axis=-1)
    return u * energy[None, :, None] / jnp.sqrt(scenario.noise_var)[:, None, None]


def cost_from_statistic(u: Array, scenario: Scenario, points: Array, method: str = "direct",
                        trig: str = "xla") -> Array:
    """Eq. 14 cost C(p) for a precomputed statistic u [L,J,M] at points [G,2] -> [G].

    method "direct": the exact sum over bins, O(G L J M). "fft": the FFT delay table with
    linear interpolation, O(G L M + L M N log N), ~0.5% accurate; needs uniform bins.
    "horner": the exact sum over bins as a polynomial in exp(i 2 pi df tau) (:func:`_cost_weighted_horner`),
    O(G L J M) multiply-adds and O(G L M) phase factors; needs uniform bins.
    ``trig``: how phase factors are computed (:func:`dpdjax.fastmath.phase_factor`).
    """
    y = _weighted_statistic(u, scenario)
    if method == "fft":
        return _cost_weighted_fft(y, scenario, points, trig=trig)
    if method == "horner":
        return _cost_weighted_horner(y, scenario, points, trig=trig)
    if method != "direct":
        raise ValueError(f"method: must be one of {COST_METHODS}, got {method!r}")
    return _cost_weighted(y, scenario, points, trig)


def _ranges_and_steering(scenario: Scenario, points: Array, trig: str = "xla") -> Tuple[Array, Array]:
    """Ranges r [G, L] m and conj(a_l(p)) [G, L, M] for candidate points [G, 2] (safe at r = 0)."""
    diff = points[:, None, :] - scenario.stations[None, :, :]  # [G, L, 2]
    sq = jnp.sum(diff * diff, axis=-1)
    pos = sq > 0
    r = jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)
    axis = jnp.stack([jnp.cos(scenario.array_angles), jnp.sin(scenario.array_angles)], -1)  # [L, 2]
    cos_theta = jnp.where(pos, jnp.sum(diff * axis[None], -1) / jnp.where(pos, r, 1.0), 0.0)  # [G, L]
    d = jnp.asarray(element_offsets(scenario.n_elements, scenario.carrier_hz), dtype=r.dtype)
    # "xla" keeps the reference expressions exactly as they were (their complex products round
    # differently from phase_factor(x, "xla")), so the reference path stays bit-identical.
    if check_trig(trig) == "xla":
        steer_conj = jnp.exp(-1j * wavenumber(scenario.carrier_hz) * cos_theta[..., None] * d)  # [G, L, M]
    else:
        steer_conj = phase_factor(-wavenumber(scenario.carrier_hz) * cos_theta[..., None] * d, trig)
    return r, steer_conj


def _cost_weighted(y: Array, scenario: Scenario, points: Array, trig: str = "xla") -> Array:
    r, steer_conj = _ranges_and_steering(scenario, points, trig)
    delay = r / SPEED_OF_LIGHT
    if trig == "xla":
        phase = jnp.exp(1j * 2 * jnp.pi * delay[..., None] * scenario.freqs)  # exp(+i w_j tau) [G, L, J]
    else:
        phase = phase_factor(2 * jnp.pi * delay[..., None] * scenario.freqs, trig)
    t = jnp.einsum("glm,ljm->glj", steer_conj, y)
    beam = jnp.sum(phase * t, axis=-1)  # [G, L]
    return jnp.sum(jnp.real(beam) ** 2 + jnp.imag(beam) ** 2, axis=-1)


def delay_table(y: Array, oversample: int = 16) -> Array:
    """Tabulate sum_j y[l,j,m] exp(i 2 pi (freqs[j] - freqs[0]) tau) on tau_n = n / (N df).

    One zero-padded FFT per (station, element), N = oversample * J, covering one delay period
    1/df. Requires uniformly spaced bins (df = freqs[1] - freqs[0]). Returns [L, N, M].
    """
    J = y.shape[1]
    n = oversample * J
    return n * jnp.fft.ifft(y, n=n, axis=1)


def _cost_weighted_fft(y: Array, scenario: Scenario, points: Array, oversample: int = 16, trig: str = "xla") -> Array:
    """Eq. 14 from the FFT delay table with linear interpolation: O(G L M) after O(L M N log N).

    The common phase exp(i 2 pi freqs[0] tau_l) of station l cancels in |.|^2, so only the
    table is needed. Linear interpolation at oversample 16 is accurate to ~0.5% (the grid
    search only ranks points; refinement uses the exact sum).
    """
    table = delay_table(y, oversample)  # [L, N, M]
    L, n, M = table.shape
    df = scenario.freqs[1] - scenario.freqs[0] if scenario.n_bins > 1 else jnp.asarray(1.0, points.dtype)
    r, steer_conj = _ranges_and_steering(scenario, points, trig)
    x = jnp.mod(r / SPEED_OF_LIGHT * df * n, n)  # fractional table index [G, L]
    i0 = jnp.floor(x).astype(jnp.int32)
    frac = (x - i0)[..., None]
    i1 = jnp.mod(i0 + 1, n)
    i0 = jnp.mod(i0, n)
    lidx = jnp.arange(L)[None, :]
    h = (1 - frac) * table[lidx, i0] + frac * table[lidx, i1]  # [G, L, M]
    beam = jnp.sum(steer_conj * h, axis=-1)
    return jnp.sum(jnp.real(beam) ** 2 + jnp.imag(beam) ** 2, axis=-1)


def _cost_weighted_horner(y: Array, scenario: Scenario, points: Array, trig: str = "xla") -> Array:
    """Eq. 14 at points [G, 2] by Horner's rule over the bins: exact (to float rounding), no table.

    With uniform bins f_j = f_0 + j df the beam of station l and element m is, up to the common
    phase exp(i 2 pi f_0 tau_l) that cancels in |.|^2,

        h_lm(tau) = sum_j y_ljm z^j,   z = exp(i 2 pi df tau),

    a polynomial in z evaluated by Horner's rule from one phase factor per (point, station),
    then b_l = sum_m conj(a_lm) h_lm and C = sum_l |b_l|^2. Written on real and imaginary
    parts with the stations, elements and bins unrolled, so that XLA's CPU backend compiles the
    whole evaluation into one vectorised loop over the points, holding [G]-sized temporaries
    only (the [G, L, M] form with reductions over the short axes, and the table's gathers,
    write every intermediate to memory: ~5x slower in ``benchmarks/breakdown.py``). Agrees with
    ``method="direct"`` to ~1e-6 relative in float32. ``trig`` as in :func:`cost_from_statistic`.
    """
    L, J, M = y.shape
    df = scenario.freqs[1] - scenario.freqs[0] if J > 1 else jnp.zeros((), points.dtype)
    px, py = points[:, 0], points[:, 1]
    ax, ay = jnp.cos(scenario.array_angles), jnp.sin(scenario.array_angles)
    d = element_offsets(scenario.n_elements, scenario.carrier_hz)
    kappa = wavenumber(scenario.carrier_hz)
    yr, yi = jnp.real(y), jnp.imag(y)
    total = jnp.zeros(points.shape[:1], yr.dtype)
    for l in range(L):
        dx, dy = px - scenario.stations[l, 0], py - scenario.stations[l, 1]
        sq = dx * dx + dy * dy
        pos = sq > 0
        r = jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)
        cos_theta = jnp.where(pos, (dx * ax[l] + dy * ay[l]) / jnp.where(pos, r, 1.0), 0.0)
        z = phase_factor((2 * math.pi / SPEED_OF_LIGHT) * df * r, trig)
        zr, zi = jnp.real(z), jnp.imag(z)
        br = bi = jnp.zeros_like(r)
        for m in range(M):
            hr, hi = yr[l, J - 1, m], yi[l, J - 1, m]
            for j in range(J - 2, -1, -1):
                hr, hi = hr * zr - hi * zi + yr[l, j, m], hr * zi + hi * zr + yi[l, j, m]
            a = phase_factor(-kappa * float(d[m]) * cos_theta, trig)  # conj(a_lm(p))
            ar, ai = jnp.real(a), jnp.imag(a)
            br, bi = br + (ar * hr - ai * hi), bi + (ar * hi + ai * hr)
        total = total + (br * br + bi * bi)
    return total


COST_METHODS = ("direct", "fft", "horner")  # how eq. 14 is evaluated at many points


def dpd_cost(z: Array, scenario: Scenario, points: Array) -> Array:
    """The corrected eq. 14 DPD cost at ``points``.

    Uses the scenario's stations, array axes, freqs, waveform, noise_var and array constants;
    never ``emitter`` or ``gains`` (the unknowns).

    Args:
      z: [L, J, K, M] complex observations.
      scenario: the known geometry and waveform.
      points: [G, 2] m, candidate emitter positions.
    Returns:
      [G] cost, maximal at the ML position estimate.
    """
    return cost_from_statistic(dpd_statistic(z, scenario), scenario, points)


def grid_points(bounds: Bounds, resolution: float = DEFAULT_RESOLUTION) -> Tuple[Array, Tuple[int, int]]:
    """Regular grid covering ``bounds`` with spacing <= ``resolution``: ([G,2] m, (nx, ny))."""
    (x0, x1), (y0, y1) = bounds
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"bounds: need xmin < xmax and ymin < ymax, got {bounds}")
    if not resolution > 0:
        raise ValueError(f"resolution: must be > 0 m, got {resolution}")
    nx = int(math.ceil((x1 - x0) / resolution - 1e-9)) + 1
    ny = int(math.ceil((y1 - y0) / resolution - 1e-9)) + 1
    gx, gy = jnp.meshgrid(jnp.linspace(x0, x1, nx), jnp.linspace(y0, y1, ny), indexing="ij")
    return jnp.stack([gx.ravel(), gy.ravel()], -1), (nx, ny)


def refine(u: Array, scenario: Scenario, p0: Array, *, radius: float = DEFAULT_RESOLUTION,
           n_iter: int = DEFAULT_N_REFINE, bounds: Bounds | None = None, derivatives: str = "autodiff",
           trig: str = "xla") -> Array:
    """Local maximisation of eq. 14 from ``p0`` [2] m by trust-region Newton steps on log C.

    Each step is the Newton step when the Hessian of -log C is positive definite, a gradient
    step otherwise, clipped to the trust radius; a step is kept only if it increases C (the
    radius then doubles, else it shrinks by 4). Used after the grid search and, warm-started,
    by the environment to track the emitter step by step.

    ``derivatives`` (static): "autodiff" (``jax.grad`` and ``jax.hessian`` of -log C; the
    reference), "closed_form" (:func:`neg_log_cost_derivatives`: the same gradient and
    Hessian from six weighted sums per station, equal to rounding; the value -log C at the
    current point comes from the same sums, so a step costs one cost evaluation fewer) or
    "horner" (the same closed form with the sums, and the cost of each trial step, by
    Horner's rule over the bins: uniform bins only; :func:`_cost_weighted_horner`). ``trig`` (static): how
    the phase factors are computed, as in :func:`dpdjax.physics.station_response`.
    """
    return _refine_weighted(_weighted_statistic(u, scenario), scenario, p0, radius=radius, n_iter=n_iter,
                            bounds=bounds, derivatives=derivatives, trig=trig)


def neg_log_cost_derivatives(u: Array, scenario: Scenario, p: Array, trig: str = "xla", sums: str = "direct"
                             ) -> Tuple[Array, Array, Array]:
    """-log C(p) of eq. 14 at one point p [2] m, its gradient [2] (1/m) and Hessian [2, 2] (1/m^2),
    in closed form (docs/design.md section 3, "Newton step in closed form"); ``sums`` (static):
    "direct" or "horner" (uniform bins), as in :func:`_neg_log_derivatives_from`."""
    return _neg_log_derivatives_from(_weighted_statistic(u, scenario), scenario, p, trig, sums)


_STORE_SUMS = True  # see _stored; False: the former program (benchmarks compare the two)


def _stored(values: Tuple[Array, ...]) -> Tuple[Array, ...]:
    """``values`` unchanged, computed once and stored before their consumers read them
    (:func:`dpdjax.fusion.materialized`).

    XLA's CPU backend fuses elementwise producers into every consumer and evaluates them once
    per output element of that consumer: the unrolled Horner chains of
    :func:`_neg_log_derivatives_from` were evaluated once per entry of the Hessian [2, 2], of
    the gradient [2] and for the cost, seven times where once does (docs/design.md section 3,
    "Newton step in closed form"). ``_STORE_SUMS = False`` restores that former program."""
    return materialized(lambda: tuple(values)) if _STORE_SUMS else tuple(values)


def _horner_sums(t: Array, z: Array, weights) -> Tuple[Array, ...]:
    """sum_j w_j t_j z^j for each weight vector w in ``weights`` ([J] arrays), by Horner's rule
    unrolled over the bins j: t [L, J] complex, z [L] complex -> one [L] array per weight."""
    J = t.shape[-1]
    out = []
    for w in weights:
        acc = w[J - 1] * t[:, J - 1]
        for j in range(J - 2, -1, -1):
            acc = acc * z + w[j] * t[:, j]
        out.append(acc)
    return tuple(out)


def _neg_log_derivatives_from(y: Array, scenario, p: Array, trig: str, sums: str) -> Tuple[Array, Array, Array]:
    """:func:`neg_log_cost_derivatives` on the weighted statistic y [L,J,M] in closed form.

    Per station l, with r the range, e the unit vector from the station to p, a the array
    axis, c = a.e the direction cosine, k_j = w_j / c0 and q_m = kappa d_m, each term of the
    beam b_l = sum_jm exp(i phi_jm) y_ljm has phase phi_jm = k_j r - q_m c, so

        grad b = i (S_k grad r - S_q grad c),
        hess b = i (S_k hess r - S_q hess c) - (S_kk rr' - S_kq (rc' + cr') + S_qq cc'),

    with S_w = sum_jm w_jm exp(i phi_jm) y_ljm for the weights w in {1, k, q, kk, kq, qq},
    grad r = e, hess r = (I - ee')/r, grad c = (a - c e)/r,
    hess c = (3c ee' - (ae' + ea') - c I)/r^2. Then C = sum_l |b_l|^2,
    grad C = 2 sum Re(conj(b) grad b), hess C = 2 sum Re(conj(grad b) grad b' + conj(b) hess b),
    and -log C has gradient -grad C / C and Hessian -hess C / C + grad C grad C' / C^2.
    A point on a station (r = 0) is treated as 1 m from it along +x.

    ``sums`` (static): the six
    weighted sums over bins as element-wise products and reductions ("direct", the former
    form) or by Horner's rule in z_l = exp(i dk r_l), dk = k_1 - k_0, with the bins unrolled ("horner", uniform
    bins; no reductions over the short axes, which XLA's CPU backend runs slowly). With
    uniform bins k_j = k_0 + j dk, every sum of station l carries the factor exp(i k_0 r_l),
    which cancels in C and its derivatives (they pair each sum with a conjugate one), so
    "horner" leaves it out: S_w = sum_j w_j t_j z^j with w_j = 1, k_j and k_j^2."""
    dtype = p.dtype
    diff = p[None, :] - scenario.stations  # [L, 2]
    r = jnp.sqrt(jnp.sum(diff * diff, axis=-1))
    on = r == 0
    r = jnp.where(on, 1.0, r)
    e = jnp.where(on[:, None], jnp.array([1.0, 0.0], dtype), diff / r[:, None])  # [L, 2]
    a = jnp.stack([jnp.cos(scenario.array_angles), jnp.sin(scenario.array_angles)], -1)  # [L, 2]
    c = jnp.sum(a * e, axis=-1)  # [L]
    q = (wavenumber(scenario.carrier_hz) * jnp.asarray(element_offsets(scenario.n_elements, scenario.carrier_hz),
                                                         dtype))  # [M] rad
    k = (2 * jnp.pi / SPEED_OF_LIGHT) * scenario.freqs.astype(dtype)  # [J] rad/m
    steer = phase_factor(-c[:, None] * q[None, :], trig)  # [L, M]
    if sums == "horner":
        M = y.shape[-1]
        t0 = sum(steer[:, m, None] * y[:, :, m] for m in range(M))  # [L, J], the short axis unrolled
        tq = sum((steer[:, m] * q[m])[:, None] * y[:, :, m] for m in range(M))
        tqq = sum((steer[:, m] * (q[m] * q[m]))[:, None] * y[:, :, m] for m in range(M))
        z = phase_factor(r * (k[1] - k[0]), trig)  # [L]
        ones = jnp.ones_like(k)
        s0, sk, skk = _horner_sums(t0, z, (ones, k, k * k))
        sq, skq = _horner_sums(tq, z, (ones, k))
        (sqq,) = _horner_sums(tqq, z, (ones,))
        s0, sk, skk, sq, skq, sqq = _stored((s0, sk, skk, sq, skq, sqq))  # once, not per derivative entry
    else:
        sy = steer[:, None, :] * y  # [L, J, M]; element-wise products and sums, not tiny batched GEMMs
        t0, tq, tqq = jnp.sum(sy, -1), jnp.sum(sy * q, -1), jnp.sum(sy * (q * q), -1)
        ph = phase_factor(r[:, None] * k[None, :], trig)  # [L, J]
        pk = ph * k
        s0, sk, skk = jnp.sum(ph * t0, -1), jnp.sum(pk * t0, -1), jnp.sum(pk * k * t0, -1)
        sq, skq, sqq = jnp.sum(ph * tq, -1), jnp.sum(pk * tq, -1), jnp.sum(ph * tqq, -1)
    eye = jnp.eye(2, dtype=dtype)
    ee = e[:, :, None] * e[:, None, :]
    ae = a[:, :, None] * e[:, None, :]
    gr, hr = e, (eye - ee) / r[:, None, None]
    gc = (a - c[:, None] * e) / r[:, None]
    hc = (3 * c[:, None, None] * ee - ae - jnp.swapaxes(ae, 1, 2) - c[:, None, None] * eye) / (r * r)[:, None, None]
    outer = lambda x, z: x[:, :, None] * z[:, None, :]
    gb = 1j * (sk[:, None] * gr - sq[:, None] * gc)  # [L, 2]
    hb = (1j * (sk[:, None, None] * hr - sq[:, None, None] * hc)
          - (skk[:, None, None] * outer(gr, gr) - skq[:, None, None] * (outer(gr, gc) + outer(gc, gr))
             + sqq[:, None, None] * outer(gc, gc)))
    cost = jnp.sum(jnp.real(s0) ** 2 + jnp.imag(s0) ** 2)
    grad_c = 2 * jnp.sum(jnp.real(jnp.conj(s0)[:, None] * gb), 0)
    hess_c = 2 * jnp.sum(jnp.real(jnp.conj(gb)[:, :, None] * gb[:, None, :] + jnp.conj(s0)[:, None, None] * hb), 0)
    cost_t = cost + jnp.finfo(dtype).tiny
    f = -jnp.log(cost_t)
    g = -grad_c / cost_t
    h = -hess_c / cost_t + grad_c[:, None] * grad_c[None, :] / (cost_t * cost_t)
    return f, g, h


def _refine_weighted(y: Array, scenario, p0: Array, *, radius: float, n_iter: int,
                     bounds: Bounds | None, derivatives: str = "autodiff", trig: str = "xla") -> Array:
    """:func:`refine` on the weighted statistic y [L,J,M] (reads only the array and bin fields)."""
    if derivatives not in DERIVATIVES:
        raise ValueError(f"derivatives: must be one of {DERIVATIVES}, got {derivatives!r}")
    cost = _cost_weighted_horner if derivatives == "horner" else _cost_weighted
    neg_log = lambda p: -jnp.log(cost(y, scenario, p[None], trig)[0] + jnp.finfo(p.dtype).tiny)
    if derivatives == "autodiff":
        grad_fn, hess_fn = jax.grad(neg_log), jax.hessian(neg_log)
        derivs = lambda p, fp: (fp, grad_fn(p), hess_fn(p))
    else:  # the closed form gives -log C(p) too: the step is compared with it (equal to rounding)
        sums = "horner" if derivatives == "horner" else "direct"
        derivs = lambda p, fp: _neg_log_derivatives_from(y, scenario, p, trig, sums)
    radius = jnp.asarray(radius, p0.dtype)

    def body(_, carry):
        p, fp, rad = carry
        fp, g, h = derivs(p, fp)
        det = h[0, 0] * h[1, 1] - h[0, 1] * h[1, 0]
        pd = (h[0, 0] > 0) & (det > 0)
        det_safe = jnp.where(pd, det, 1.0)
        newton = -jnp.array([h[1, 1] * g[0] - h[0, 1] * g[1], h[0, 0] * g[1] - h[1, 0] * g[0]]) / det_safe
        gnorm = jnp.sqrt(jnp.sum(g * g)) + jnp.finfo(p.dtype).tiny
        step = jnp.where(pd, newton, -g / gnorm * rad)
        snorm = jnp.sqrt(jnp.sum(step * step)) + jnp.finfo(p.dtype).tiny
        step = step * jnp.minimum(1.0, rad / snorm)
        p_new = p + step
        if bounds is not None:
            p_new = jnp.clip(p_new, jnp.array([bounds[0][0], bounds[1][0]]), jnp.array([bounds[0][1], bounds[1][1]]))
        f_new = neg_log(p_new)
        accept = f_new <= fp
        p = jnp.where(accept, p_new, p)
        fp = jnp.where(accept, f_new, fp)
        rad = jnp.where(accept, jnp.minimum(2 * rad, 4 * radius), rad / 4)
        return p, fp, rad

    f0 = neg_log(p0) if derivatives == "autodiff" else jnp.zeros((), p0.dtype)  # closed form: not read
    p, _, _ = jax.lax.fori_loop(0, n_iter, body, (p0, f0, radius))
    return p


@functools.partial(jax.jit, static_argnames=("bounds", "resolution", "n_refine", "method"))
def estimate(z: Array, scenario: Scenario, *, bounds: Bounds,
             resolution: float = DEFAULT_RESOLUTION, n_refine: int = DEFAULT_N_REFINE,
             method: str = "fft") -> Array:
    """DPD position estimate (eq. 14): coarse grid over ``bounds``, then Newton refinement.

    Args:
      z: [L, J, K, M] complex observations.
      scenario: known geometry and waveform (``emitter`` and ``gains`` are not used).
      bounds: static ((xmin, xmax), (ymin, ymax)) m, the search region.
      resolution: static grid spacing, m. Must resolve the cost's mainlobe (about
        c / (J df) wide in range); the default 100 m suits the default 640 kHz band.
      n_refine: static number of trust-region Newton steps.
      method: static, how the grid search evaluates eq. 14: "fft" (default; uniform bins),
        "horner" (exact, uniform bins) or "direct" (the reference sum); see
        :func:`cost_from_statistic`. Refinement always uses the exact sum.
    Returns:
      [2] m, the estimate.

    Example:
      >>> world = World.default()
      >>> sc = world.scenario(jnp.array([[2e3, 0.], [0., 2e3], [-2e3, -5e2]]))
      >>> p = estimate(mean_signal(sc), sc, bounds=((-5e3, 5e3), (-5e3, 5e3)))
    """
    u = dpd_statistic(z, scenario)
    return estimate_from_statistic(u, scenario, bounds=bounds, resolution=resolution, n_refine=n_refine,
                                   method=method)


def estimate_from_statistic(u: Array, scenario: Scenario, *, bounds: Bounds,
                            resolution: float = DEFAULT_RESOLUTION,
                            n_refine: int = DEFAULT_N_REFINE, method: str = "fft", trig: str = "xla",
                            derivatives: str = "autodiff") -> Array:
    """:func:`estimate` from the statistic u [L,J,M] (see :func:`dpd_statistic`).  -> [2] m.

    ``trig`` and ``derivatives`` as in :func:`refine` (the defaults are the reference)."""
    pts, _ = grid_points(bounds, resolution)
    pts = pts.astype(jnp.real(u).dtype)
    search = lambda: cost_from_statistic(u, scenario, pts, method=method, trig=trig)
    # "horner": stored before the argmax, whose reduction would otherwise absorb the loop unvectorised
    cost = materialized(search) if method == "horner" else search()
    p0 = pts[jnp.argmax(cost)]
    return refine(u, scenario, p0, radius=resolution, n_iter=n_refine, bounds=bounds, derivatives=derivatives,
                  trig=trig)


@functools.partial(jax.jit, static_argnames=("n", "bounds", "resolution", "n_refine", "batch_size"))
def rmse(key: Array, scenario: Scenario, n: int, *, bounds: Bounds,
         resolution: float = DEFAULT_RESOLUTION, n_refine: int = DEFAULT_N_REFINE,
         batch_size: int = 64) -> Array:
    """Monte-Carlo RMSE of :func:`estimate` over ``n`` noise realisations (eq. 28).  -> [] m.

    RMSE = sqrt(1/n sum_k ||p_hat_k - p||^2). Realisations run vmapped in batches of
    ``batch_size`` (bounding memory: the grid search holds [G, L, J] per realisation).
    """
    return jnp.sqrt(jnp.mean(squared_errors(key, scenario, n, bounds=bounds, resolution=resolution,
                                            n_refine=n_refine, batch_size=batch_size)))


def squared_errors(key: Array, scenario: Scenario, n: int, *, bounds: Bounds,
                   resolution: float = DEFAULT_RESOLUTION, n_refine: int = DEFAULT_N_REFINE,
                   batch_size: int = 64) -> Array:
    """||p_hat_k - p||^2 for ``n`` independent realisations.  -> [n] m^2."""
    def one(k):
        p_hat = estimate_from_statistic(dpd_statistic(synthesize(k, scenario), scenario), scenario,
                                        bounds=bounds, resolution=resolution, n_refine=n_refine)
        return jnp.sum((p_hat - scenario.emitter) ** 2)

    return jax.lax.map(one, jax.random.split(key, n), batch_size=min(batch_size, n))


# ---------------------------------------------------------------------------------------
# SEVERAL EMITTERS (eqs. 12-14 for H transmitters; docs/design.md section 3)
# ---------------------------------------------------------------------------------------
# With Q_j = waveform_gram(waveforms) [J, H, H] (Q_j[h, h'] = sum_k conj(s_h) s_h'), the
# matched-filter outputs y_h(l, j) = sum_k conj(s_h(j,k)) z_l(j,k) satisfy y = Q_j U on noise-free
# data, so eq. 12, U(j) = Z_zv(j) Z_vv(j)^-1, is U = Q_j^-1 y per bin: U_h(l, j) = b_lh gamma_l(p_h)(j)
# exactly, every other emitter removed, with noise CN(0, sigma_l^2 Q_j^-1) across h.
#
# Per emitter (eqs. 13-14): u_h's noise is CN(0, sigma_l^2 / E_hj I_M) with the effective energy
# E_hj = 1 / [Q_j^-1]_hh (the energy of s_h orthogonal to the other waveforms; E_hj = S_j for
# H = 1), so eq. 14 on u_h weights bin j by E_hj: the ML position from u_h alone. With correlated
# waveforms that loses the information the other emitters' known structure carries (a factor
# 1 - rho^2 for well-separated emitters of equal energy); :func:`refine_joint` recovers it by
# maximising the joint likelihood, concentrated over all gains:
#     C(p_1..p_H) = sum_l sigma_l^-2 c_l^H T_l^-1 c_l,
#     c_lh = sum_jm conj(gamma_lh(j,m)) y_lh(j,m),   T_l[h,h'] = sum_jm conj(gamma_lh) Q_j[h,h'] gamma_lh',
# (gamma_lh = gamma_l(p_h)), which for H = 1 is eq. 14 divided by M S.


def matched_filter_multi(z: Array, waveforms: Array) -> Array:
    """y_h(l, j) = sum_k conj(s_h(j,k)) z_l(j,k) (K times the paper's Z_zv).  z [L,J,K,M] -> [H,L,J,M]."""
    return jnp.einsum("hjk,ljkm->hljm", jnp.conj(waveforms), z)


def _decorrelate(y: Array, gram: Array) -> Array:
    """U[:, l, j, m] = Q_j^-1 y[:, l, j, m].  y [H,L,J,M], gram [J,H,H] -> [H,L,J,M]."""
    H, L, J, M = y.shape
    yj = jnp.transpose(y, (2, 0, 1, 3)).reshape(J, H, L * M)
    x = jnp.linalg.solve(gram.astype(y.dtype), yj)
    return jnp.transpose(x.reshape(J, H, L, M), (1, 2, 0, 3))


def dpd_statistic_multi(z: Array, ms: MultiScenario) -> Array:
    """Eq. 12 for H emitters: U(j) = Z_zv(j) Z_vv(j)^-1, emitter axis first.  z [L,J,K,M] -> [H,L,J,M].

    Z_zv(j) = (1/K) sum_k z(j,k) v(j,k)^H, Z_vv(j) = (1/K) sum_k v v^H, v = (s_1..s_H). Computed as
    Q_j^-1 y (see the section comment). U[h] is the paper's u_h; for H = 1 it is
    :func:`dpd_statistic`. Needs every Z_vv(j) invertible (K >= H, independent waveforms).
    """
    return _decorrelate(matched_filter_multi(z, ms.waveforms), waveform_gram(ms.waveforms))


def noise_estimate_multi(z: Array, ms: MultiScenario) -> Array:
    """Per-station noise variance from the eq. 12 least-squares residual.  [L].

    sigma_hat_l^2 = sum_jkm |z_l(j,k) - sum_h s_h(j,k) U_h(l,j)|^2 / ((K-H) J M): unbiased
    (needs K > H); :func:`noise_estimate` for H = 1.
    """
    u = dpd_statistic_multi(z, ms)
    resid = z - jnp.einsum("hljm,hjk->ljkm", u, ms.waveforms)
    dof = max(ms.n_snapshots - ms.n_emitters, 1) * ms.n_bins * ms.n_elements
    return jnp.sum(jnp.abs(resid) ** 2, axis=(1, 2, 3)) / dof


def _weighted_statistic_multi(u: Array, ms: MultiScenario) -> Array:
    """E_hj u_h(l, j) / sigma_l: eq. 14's data term for each emitter.  [H, L, J, M]."""
    e = effective_energy(ms.waveforms).astype(jnp.real(u).dtype)
    return u * e[:, None, :, None] / jnp.sqrt(ms.noise_var)[None, :, None, None]


def cost_multi_from_statistic(u: Array, ms: MultiScenario, points: Array, method: str = "direct") -> Array:
    """Eq. 14 for each emitter from its own u_h: u [H,L,J,M], points [G,2] -> [H, G].

    C_h(p) = sum_l sigma_l^-2 |sum_j E_hj exp(+i w_j tau_l(p)) a_l(p)^H u_h(l, j)|^2 (eq. 13 with
    the corrected weights; see :func:`effective_energy`). ``method`` as in :func:`cost_from_statistic`.
    """
    y = _weighted_statistic_multi(u, ms)
    if method == "fft":
        return jax.vmap(lambda yh: _cost_weighted_fft(yh, ms, points))(y)
    if method == "horner":
        return jax.vmap(lambda yh: _cost_weighted_horner(yh, ms, points))(y)
    if method != "direct":
        raise ValueError(f"method: must be one of {COST_METHODS}, got {method!r}")
    return jax.vmap(lambda yh: _cost_weighted(yh, ms, points))(y)


def estimate_each_from_statistic(u: Array, ms: MultiScenario, *, bounds: Bounds,
                                 resolution: float = DEFAULT_RESOLUTION, n_refine: int = DEFAULT_N_REFINE,
                                 method: str = "fft") -> Array:
    """Eqs. 13-14 per emitter: grid search of C_h over ``bounds`` and Newton refinement, vmapped over h.

    u [H,L,J,M] (from :func:`dpd_statistic_multi`) -> [H, 2] m. Emitter h is found from u_h alone.
    """
    if method not in COST_METHODS:
        raise ValueError(f"method: must be one of {COST_METHODS}, got {method!r}")
    pts, _ = grid_points(bounds, resolution)
    pts = pts.astype(jnp.real(u).dtype)
    y = _weighted_statistic_multi(u, ms)

    def one(yh):
        cost = (_cost_weighted_fft(yh, ms, pts) if method == "fft" else
                materialized(lambda: _cost_weighted_horner(yh, ms, pts)) if method == "horner" else
                _cost_weighted(yh, ms, pts))
        return _refine_weighted(yh, ms, pts[jnp.argmax(cost)], radius=resolution, n_iter=n_refine,
                                bounds=bounds)

    return jax.vmap(one)(y)


def refine_each(u: Array, ms: MultiScenario, p0: Array, *, radius: float = DEFAULT_RESOLUTION,
                n_iter: int = DEFAULT_N_REFINE, bounds: Bounds | None = None, derivatives: str = "autodiff",
                trig: str = "xla") -> Array:
    """Eq. 14 refinement of each emitter from its own column u_h, warm-started at p0 [H, 2] m.  -> [H, 2] m.

    :func:`refine` on the weighted statistic E_hj u_h / sigma_l (the Newton stage of
    :func:`estimate_each_from_statistic`), vmapped over h; ``derivatives`` and ``trig`` as there.
    Cheaper than :func:`refine_joint` (2 x 2 Newton systems, the closed-form derivatives
    available), and asymptotically efficient for the decoupled model of each u_h
    (:func:`dpdjax.crlb.decoupled_fisher_information`). The environment's tracker.
    """
    y = _weighted_statistic_multi(u, ms)
    return jax.vmap(lambda yh, p: _refine_weighted(yh, ms, p, radius=radius, n_iter=n_iter, bounds=bounds,
                                                   derivatives=derivatives, trig=trig))(y, p0)


def _joint_terms(y: Array, gram: Array, ms: MultiScenario, emitters: Array) -> Tuple[Array, Array]:
    """c [L, H] and T [L, H, H] of the concentrated joint likelihood at candidate emitters [H, 2]."""
    r, steer_conj = _ranges_and_steering(ms, emitters)  # [H, L], [H, L, M]
    phase = jnp.exp(1j * 2 * jnp.pi * (r / SPEED_OF_LIGHT)[..., None] * ms.freqs)  # exp(+i w tau) [H, L, J]
    c = jnp.einsum("hlj,hlm,hljm->lh", phase, steer_conj, y)
    arr = jnp.einsum("hlm,glm->lhg", steer_conj, jnp.conj(steer_conj))
    dly = jnp.einsum("hlj,glj,jhg->lhg", phase, jnp.conj(phase), gram.astype(phase.dtype))
    return c, arr * dly


def joint_cost_from_statistic(u: Array, ms: MultiScenario, emitters: Array) -> Array:
    """Concentrated joint log-likelihood term C(p_1..p_H) (section comment) at emitters [H, 2].  -> [].

    Maximal at the joint ML positions; for H = 1 it is eq. 14's C(p) / (M S).
    """
    gram = waveform_gram(ms.waveforms)
    y = jnp.einsum("jhg,gljm->hljm", gram.astype(u.dtype), u)
    return _joint_cost(y, gram, ms, emitters)


def _joint_cost(y: Array, gram: Array, ms: MultiScenario, emitters: Array) -> Array:
    c, t = _joint_terms(y, gram, ms, emitters)
    quad = jnp.real(jnp.einsum("lh,lh->l", jnp.conj(c), jnp.linalg.solve(t, c[..., None])[..., 0]))
    return jnp.sum(quad / ms.noise_var)


def refine_joint(u: Array, ms: MultiScenario, p0: Array, *, radius: float = DEFAULT_RESOLUTION,
                 n_iter: int = DEFAULT_N_REFINE, bounds: Bounds | None = None) -> Array:
    """Joint ML refinement of all positions p0 [H, 2] m by trust-region Newton on -log C.  -> [H, 2] m.

    C is :func:`joint_cost_from_statistic`. As :func:`refine`, in 2H dimensions: the Newton step
    where the Hessian is positive definite (by its eigenvalues), a gradient step of the trust
    length otherwise, clipped to the trust radius (Euclidean norm over all 2H coordinates) and
    to ``bounds``; kept only if C increases.
    """
    H = p0.shape[0]
    gram = waveform_gram(ms.waveforms)
    y = jnp.einsum("jhg,gljm->hljm", gram.astype(u.dtype), u)
    tiny = jnp.finfo(p0.dtype).tiny
    neg_log = lambda q: -jnp.log(_joint_cost(y, gram, ms, q.reshape(H, 2)) + tiny)
    grad_fn = jax.grad(neg_log)
    hess_fn = jax.hessian(neg_log)
    radius = jnp.asarray(radius, p0.dtype)
    lo = hi = None
    if bounds is not None:
        lo = jnp.tile(jnp.array([bounds[0][0], bounds[1][0]], p0.dtype), H)
        hi = jnp.tile(jnp.array([bounds[0][1], bounds[1][1]], p0.dtype), H)

    def body(_, carry):
        q, fq, rad = carry
        g = grad_fn(q)
        h = hess_fn(q)
        h = 0.5 * (h + h.T)
        evals, evecs = jnp.linalg.eigh(h)
        pd = evals[0] > 0
        evals_safe = jnp.where(pd, evals, 1.0)
        newton = -evecs @ ((evecs.T @ g) / evals_safe)
        gnorm = jnp.sqrt(jnp.sum(g * g)) + tiny
        step = jnp.where(pd, newton, -g / gnorm * rad)
        snorm = jnp.sqrt(jnp.sum(step * step)) + tiny
        q_new = q + step * jnp.minimum(1.0, rad / snorm)
        if bounds is not None:
            q_new = jnp.clip(q_new, lo, hi)
        f_new = neg_log(q_new)
        accept = f_new <= fq
        q = jnp.where(accept, q_new, q)
        fq = jnp.where(accept, f_new, fq)
        rad = jnp.where(accept, jnp.minimum(2 * rad, 4 * radius), rad / 4)
        return q, fq, rad

    q0 = p0.reshape(-1)
    q, _, _ = jax.lax.fori_loop(0, n_iter, body, (q0, neg_log(q0), radius))
    return q.reshape(H, 2)


def estimate_multi_from_statistic(u: Array, ms: MultiScenario, *, bounds: Bounds,
                                  resolution: float = DEFAULT_RESOLUTION, n_refine: int = DEFAULT_N_REFINE,
                                  n_joint: int = DEFAULT_N_REFINE, method: str = "fft") -> Array:
    """:func:`estimate_multi` from the eq. 12 statistic u [H,L,J,M].  -> [H, 2] m."""
    p = estimate_each_from_statistic(u, ms, bounds=bounds, resolution=resolution, n_refine=n_refine,
                                     method=method)
    if n_joint > 0:
        p = refine_joint(u, ms, p, radius=resolution, n_iter=n_joint, bounds=bounds)
    return p


@functools.partial(jax.jit, static_argnames=("bounds", "resolution", "n_refine", "n_joint", "method"))
def estimate_multi(z: Array, ms: MultiScenario, *, bounds: Bounds, resolution: float = DEFAULT_RESOLUTION,
                   n_refine: int = DEFAULT_N_REFINE, n_joint: int = DEFAULT_N_REFINE,
                   method: str = "fft") -> Array:
    """DPD positions of H emitters: eq. 12, then eqs. 13-14 per emitter, then joint refinement.

    Each emitter is searched over the whole of ``bounds`` from its own u_h (vmapped over h),
    refined with ``n_refine`` Newton steps on its eq. 14 cost, and then all positions are
    refined together with ``n_joint`` steps of :func:`refine_joint` (the joint ML, which reaches
    the joint CRLB with correlated waveforms; ``n_joint = 0`` leaves the per-emitter eq. 14
    estimates). Never reads ``emitters`` or ``gains``.

    Args:
      z: [L, J, K, M] complex observations (e.g. :func:`dpdjax.physics.synthesize_multi`).
      ms: known geometry and waveforms [H, J, K].
      bounds, resolution, n_refine, method: static, as in :func:`estimate`; n_joint: static int.
    Returns:
      [H, 2] m, one row per emitter (in the order of ``ms.waveforms``).

    Example:
      >>> ms = make_multi_scenario(stations=jnp.array([[2e3, 0.], [0., 2e3], [-2e3, -5e2]]),
      ...                          emitters=jnp.array([[0., 0.], [500., 0.]]))
      >>> p = estimate_multi(mean_signal_multi(ms), ms, bounds=((-5e3, 5e3), (-5e3, 5e3)))
    """
    u = dpd_statistic_multi(z, ms)
    return estimate_multi_from_statistic(u, ms, bounds=bounds, resolution=resolution, n_refine=n_refine,
                                         n_joint=n_joint, method=method)


def squared_errors_multi(key: Array, ms: MultiScenario, n: int, *, bounds: Bounds,
                         resolution: float = DEFAULT_RESOLUTION, n_refine: int = DEFAULT_N_REFINE,
                         n_joint: int = DEFAULT_N_REFINE, batch_size: int = 64) -> Array:
    """||p_hat_h - p_h||^2 per emitter for ``n`` realisations of full synthesis.  -> [n, H] m^2."""
    def one(k):
        u = dpd_statistic_multi(synthesize_multi(k, ms), ms)
        p_hat = estimate_multi_from_statistic(u, ms, bounds=bounds, resolution=resolution,
                                              n_refine=n_refine, n_joint=n_joint)
        return jnp.sum((p_hat - ms.emitters) ** 2, axis=-1)

    return jax.lax.map(one, jax.random.split(key, n), batch_size=min(batch_size, n))


@functools.partial(jax.jit, static_argnames=("n", "bounds", "resolution", "n_refine", "n_joint", "batch_size"))
def rmse_multi(key: Array, ms: MultiScenario, n: int, *, bounds: Bounds,
               resolution: float = DEFAULT_RESOLUTION, n_refine: int = DEFAULT_N_REFINE,
               n_joint: int = DEFAULT_N_REFINE, batch_size: int = 64) -> Array:
    """Per-emitter Monte-Carlo RMSE of :func:`estimate_multi` (eq. 28 for each h).  -> [H] m."""
    se = squared_errors_multi(key, ms, n, bounds=bounds, resolution=resolution, n_refine=n_refine,
                              n_joint=n_joint, batch_size=batch_size)
    return jnp.sqrt(jnp.mean(se, axis=0))
