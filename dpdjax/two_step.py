"""Two-step location: per-station measurements, then a position fix (docs/design.md section 4b).

Step 1, each station on its own data:

* **Direction cosine** c_l = u_l . e_l(p) (:func:`station_cosines`). A ULA measures only the
  angle between its axis and the incoming direction, i.e. cos(theta), which is front/back
  ambiguous; the fix below therefore uses the cos(theta) measurement model directly and never
  needs a resolved bearing. The estimate maximises the beam power a(c)^H R_l a(c) over
  c in [-1, 1] (grid of 32 M points, then Newton), with R_l the station's weighted sample
  covariance: R_l = sum_j S_j u_l(j) u_l(j)^H for the eq. 12 statistic
  (:func:`covariance_from_statistic`: ML with a free amplitude per bin) and
  R_l = sum_n z_l(n) z_l(n)^H / N for the aoa model's snapshots
  (:func:`covariance_from_snapshots`: the single-source ML of the Gaussian model).
* **Time of arrival** tau_l (:func:`station_delays`) from the eq. 12 statistic: the maximiser of
  sum_m |sum_j S_j exp(i w_j tau) u_l(j, m)|^2 (the elements summed incoherently, which loses
  no delay information since the bearing phase is orthogonal to it), by the FFT delay table and
  Newton. Modulo the delay period 1/df; with an unknown transmit time it is tau_l + t0.

Each measurement comes with its Fisher information, computed from the data (estimated powers)
and the known noise variances: it is the weight of step 2.

Step 2, the fix:

* **Bearing triangulation** (:func:`triangulate`). Every front/back choice of every station
  (2^L) gives bearing lines; pseudo-linear weighted least squares on them (Stansfield's
  estimator: minimise sum_l w_l (n_l . (p - p_l))^2 / r_l^2, two passes for r_l) gives a start,
  then Levenberg-Marquardt Gauss-Newton on the cos(theta) model
  sum_l F_c,l (c_l - u_l . e_l(p))^2. The candidate with the smallest final cost wins: the
  wrong front/back choices do not fit the cosines.
* **TOA + bearing fix** (:func:`toa_bearing_fix`, known transmit time: the dpd system). Gauss-Newton
  on the absolute ranges c tau_l (wrapped modulo c / df) and the cosines together, each weighted
  by its information, from the linear range-intersection start and the triangulation start.
* **TDOA fix** (:func:`tdoa_fix`). Range differences d_i = c (tau_i - tau_ref) against a reference
  station, with their full covariance (the reference's error is common to all). Chan & Ho
  (1994) two-stage closed form for L >= 4 (for L = 3: the linear equations give p as a function
  of the reference range r_1 and r_1^2 = ||p - p_1||^2 is a quadratic, both roots kept), then
  Gauss-Newton on the exact hyperbolic model. Delays are only known modulo 1/df, so each
  difference has two candidates within the physical limit |d_i| <= ||p_i - p_ref||; all
  combinations are tried and the best weighted fit wins.

All are asymptotically efficient for their own measurements: triangulation attains the aoa
bound (:func:`dpdjax.systems.fisher_aoa`), the TOA + bearing fix the dpd bound, the TDOA fix the
information of the delays alone.
"""

from __future__ import annotations

import functools
import itertools
from typing import Tuple

import jax
import jax.numpy as jnp
import numpy as np

from dpdjax.crlb import waveform_constants
from dpdjax.estimator import Bounds, delay_table
from dpdjax.physics import SPEED_OF_LIGHT, Scenario, element_offsets, wavenumber

Array = jax.Array


# ---------------------------------------------------------------------------------------
# STEP 1: PER-STATION MEASUREMENTS
# ---------------------------------------------------------------------------------------
def covariance_from_statistic(u: Array, scenario: Scenario) -> Array:
    """R_l = sum_j S_j u_l(j) u_l(j)^H from the eq. 12 statistic u [L, J, M].  -> [L, M, M]."""
    s_j = jnp.sum(jnp.abs(scenario.waveform) ** 2, axis=-1).astype(jnp.real(u).dtype)
    return jnp.einsum("j,ljm,ljn->lmn", s_j, u, jnp.conj(u))


def covariance_from_snapshots(z: Array) -> Array:
    """R_l = sum_n z_l(n) z_l(n)^H / N from snapshots z [L, N, M].  -> [L, M, M]."""
    return jnp.einsum("lnm,lnk->lmk", z, jnp.conj(z)) / z.shape[1]


def _phases(scenario: Scenario, dtype) -> Array:
    """q_m = kappa d_m, the element phase per unit direction cosine.  [M] rad."""
    return jnp.asarray(wavenumber(scenario.carrier_hz) * element_offsets(scenario.n_elements, scenario.carrier_hz),
                       dtype)


def beam_power(r: Array, q: Array, c: Array) -> Array:
    """a(c)^H R a(c) for one covariance R [M, M], a_m = exp(i q_m c).  c [...] -> [...] (real)."""
    a = jnp.exp(1j * q * c[..., None])
    return jnp.real(jnp.einsum("...m,mn,...n->...", jnp.conj(a), r.astype(a.dtype), a))


def station_cosines(cov: Array, scenario: Scenario, n_newton: int = 8) -> Array:
    """Each station's direction-cosine estimate: argmax_c a(c)^H R_l a(c), c in [-1, 1].  -> [L].

    Grid of 32 M points over [-1, 1), then ``n_newton`` Newton steps (ascent only). With
    half-wavelength spacing a(c + 2) = a(c) up to a common phase, so the beam power is periodic
    in c with period 2 (c = -1 and c = +1, both endfire, are the same direction cosine); the
    search runs on that circle and the result is wrapped into [-1, 1).
    cov [L, M, M] from :func:`covariance_from_statistic` or :func:`covariance_from_snapshots`.
    """
    dtype = jnp.real(cov).dtype
    q = _phases(scenario, dtype)
    n_grid = 32 * scenario.n_elements
    grid = (-1.0 + 2.0 * jnp.arange(n_grid) / n_grid).astype(dtype)
    wrap = lambda c: jnp.mod(c + 1.0, 2.0) - 1.0
    max_step = 0.5 / scenario.n_elements

    def one(r):
        f = lambda c: beam_power(r, q, c)
        c = grid[jnp.argmax(f(grid))]
        d1, d2 = jax.grad(f), jax.grad(jax.grad(f))

        def body(_, c):
            g, h = d1(c), d2(c)
            step = jnp.where(h < 0, -g / jnp.where(h < 0, h, 1.0), 0.0)
            step = jnp.clip(step, -max_step, max_step)
            c_new = c + step
            # Below 1e-6 the objective cannot resolve the step (rounding): a Newton step there is exact.
            return jnp.where((f(c_new) >= f(c)) | (jnp.abs(step) < 1e-6), c_new, c)

        return wrap(jax.lax.fori_loop(0, n_newton, body, c))

    return jax.vmap(one)(cov)


def cosine_information(cov: Array, cosines: Array, scenario: Scenario, source: str) -> Array:
    """Fisher information on each station's direction cosine, from estimated powers.  -> [L] (1/unit^2).

    ``source`` "statistic": F_c = eta_hat A with eta_hat = 2 |b_hat|^2 S / sigma^2 and
    |b_hat|^2 = (a^H R a - J M sigma^2) / (M^2 S) (the bias of a^H R a removed). "snapshots":
    the Gaussian model's F_c = 2 N P^2 M A / (sigma^2 (sigma^2 + M P)) with
    P_hat = (a^H R a / M - sigma^2) / M. A = kappa^2 D2 = sum_m q_m^2. Powers floored at 0.
    """
    dtype = jnp.real(cov).dtype
    q = _phases(scenario, dtype)
    a2 = jnp.sum(q * q)
    m = scenario.n_elements
    sig2 = scenario.noise_var.astype(dtype)
    power = jax.vmap(lambda r, c: beam_power(r, q, c))(cov, cosines)  # a^H R a [L]
    if source == "statistic":
        s_total, _ = waveform_constants(scenario.waveform, scenario.freqs)
        b2 = jnp.maximum(power - scenario.n_bins * m * sig2, 0.0) / (m * m * s_total)
        return 2 * b2 * s_total / sig2 * a2
    if source == "snapshots":
        n = scenario.n_bins * scenario.n_snapshots
        p = jnp.maximum(power / m - sig2, 0.0) / m
        return 2 * n * p * p * m * a2 / (sig2 * (sig2 + m * p))
    raise ValueError(f"source: must be 'statistic' or 'snapshots', got {source!r}")


def station_delays(u: Array, scenario: Scenario, *, oversample: int = 16, n_newton: int = 8
                   ) -> Tuple[Array, Array]:
    """Each station's time of arrival from the eq. 12 statistic u [L, J, M] (uniform bins).

    tau_l = argmax_tau sum_m |sum_j S_j exp(i w_j tau) u_l(j, m)|^2 over one delay period
    [0, 1/df): the FFT delay table (N = oversample J samples), then ``n_newton`` Newton steps on
    the exact sum. Returns (tau [L] s, Fisher information on tau [L] 1/s^2), the latter
    eta_hat M B2 with eta_hat = 2 |b_hat|^2 S / sigma^2 estimated from the peak.
    """
    dtype = jnp.real(u).dtype
    s_j = jnp.sum(jnp.abs(scenario.waveform) ** 2, axis=-1).astype(dtype)
    y = u * s_j[None, :, None]
    table = delay_table(y, oversample)  # [L, N, M]
    n = table.shape[1]
    df = scenario.freqs[1] - scenario.freqs[0]
    w = 2 * jnp.pi * (scenario.freqs - jnp.mean(scenario.freqs)).astype(dtype)  # centred: same |.|

    def one(y_l, t_l):
        prof = jnp.sum(jnp.abs(t_l) ** 2, -1)  # [N]
        tau = jnp.argmax(prof) / (n * df)
        f = lambda t: jnp.sum(jnp.abs(jnp.sum(jnp.exp(1j * w * t)[:, None] * y_l, 0)) ** 2)
        d1, d2 = jax.grad(f), jax.grad(jax.grad(f))
        step_max = 1.0 / (n * df)

        def body(_, t):
            g, h = d1(t), d2(t)
            step = jnp.where(h < 0, -g / jnp.where(h < 0, h, 1.0), 0.0)
            step = jnp.clip(step, -step_max, step_max)
            t_new = t + step
            # Near the peak rounding hides the gain of a tiny step; the Newton step is exact there.
            return jnp.where((f(t_new) >= f(t)) | (jnp.abs(step) < 1e-4 * step_max), t_new, t)

        tau = jax.lax.fori_loop(0, n_newton, body, tau.astype(dtype))
        return tau, f(tau)

    tau, peak = jax.vmap(one)(y, table)
    s_total, b2 = waveform_constants(scenario.waveform, scenario.freqs)
    m = scenario.n_elements
    sig2 = scenario.noise_var.astype(dtype)
    # E peak = |b|^2 M S^2 + M sigma^2 S at the true delay.
    gain2 = jnp.maximum(peak - m * sig2 * s_total, 0.0) / (m * s_total ** 2)
    return tau, 2 * gain2 * s_total / sig2 * m * b2


# ---------------------------------------------------------------------------------------
# STEP 2: POSITION FIXES
# ---------------------------------------------------------------------------------------
def _solve2(a: Array, b: Array) -> Tuple[Array, Array]:
    """Solve a 2x2 system; (x, ok) with x = 0 where a is singular."""
    det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    ok = jnp.abs(det) > 1e-14 * (jnp.abs(a[0, 0]) + jnp.abs(a[1, 1])) ** 2
    d = jnp.where(ok, det, 1.0)
    x = jnp.array([a[1, 1] * b[0] - a[0, 1] * b[1], a[0, 0] * b[1] - a[1, 0] * b[0]]) / d
    return jnp.where(ok, x, 0.0), ok


def gauss_newton(residual_fn, weight: Array, p0: Array, n_iter: int = 12) -> Tuple[Array, Array]:
    """Levenberg-Marquardt on cost(p) = rho(p)^T W rho(p), p [2] m, W [n, n].  -> (p, cost).

    Jacobian by ``jax.jacfwd``; a step is kept only if the cost does not increase (damping
    divided by 10), otherwise the damping grows by 10. Starts nearly undamped (Gauss-Newton).
    """
    cost = lambda p: (lambda r: r @ weight @ r)(residual_fn(p))
    jac_fn = jax.jacfwd(residual_fn)

    def body(_, carry):
        p, c, lam = carry
        rho, jac = residual_fn(p), jac_fn(p)
        jtw = jac.T @ weight
        a = jtw @ jac
        a = a + lam * jnp.diag(jnp.diag(a))
        step, ok = _solve2(a, -jtw @ rho)
        p_new = p + step
        c_new = cost(p_new)
        accept = ok & (c_new <= c) & jnp.all(jnp.isfinite(p_new))
        return (jnp.where(accept, p_new, p), jnp.where(accept, c_new, c),
                jnp.where(accept, lam / 10, lam * 10))

    p, c, _ = jax.lax.fori_loop(0, n_iter, body, (p0, cost(p0), jnp.asarray(1e-9, p0.dtype)))
    return p, c


def _wrap_centred(x: Array, span) -> Array:
    """x wrapped into [-span / 2, span / 2): a range (difference) known modulo ``span`` m."""
    return jnp.mod(x + span / 2, span) - span / 2


def _ranges(stations: Array, p: Array) -> Tuple[Array, Array]:
    """Ranges [L] (floored at 1 mm) and unit vectors [L, 2] from stations [L, 2] to p [2]."""
    diff = p[None, :] - stations
    sq = jnp.sum(diff * diff, -1)
    r = jnp.sqrt(jnp.maximum(sq, 1e-6))
    return r, diff / r[:, None]


def _in_bounds(p: Array, bounds: Bounds | None, margin: float) -> Array:
    if bounds is None:
        return jnp.asarray(True)
    (x0, x1), (y0, y1) = bounds
    return (p[0] >= x0 - margin) & (p[0] <= x1 + margin) & (p[1] >= y0 - margin) & (p[1] <= y1 + margin)


def triangulate(stations: Array, array_angles: Array, cosines: Array, info: Array, *,
                bounds: Bounds | None = None, n_iter: int = 12) -> Array:
    """Position from direction cosines c_l = u_l . e_l(p) with information ``info`` [L].  -> [2] m.

    For every front/back choice s in {+1, -1}^L the bearings theta_l = psi_l + s_l arccos(c_l)
    give lines n_l . (p - p_l) = 0, n_l = (-sin theta_l, cos theta_l); pseudo-linear WLS on them
    (weights info_l (1 - c_l^2) / r_l^2, r_l from a first unit-range pass) starts Gauss-Newton
    on sum_l info_l (c_l - u_l . e_l(p))^2. The lowest final cost wins (candidates outside
    ``bounds``, if given, are excluded). Needs L >= 2 stations not all on one bearing line;
    L = 2 can be genuinely ambiguous (up to four points fit two cosines).
    """
    L = stations.shape[0]
    dtype = stations.dtype
    axis = jnp.stack([jnp.cos(array_angles), jnp.sin(array_angles)], -1)
    c = jnp.clip(cosines, -1.0, 1.0)
    off = jnp.arccos(c)
    signs = jnp.asarray(np.array(list(itertools.product((1.0, -1.0), repeat=L))), dtype)  # [2^L, L]
    w_theta = info * (1 - c * c)

    def residual(p):
        _, e = _ranges(stations, p)
        return c - jnp.sum(axis * e, -1)

    weight = jnp.diag(info)
    centroid = jnp.mean(stations, 0)

    def candidate(s):
        theta = array_angles + s * off
        nrm = jnp.stack([-jnp.sin(theta), jnp.cos(theta)], -1)  # [L, 2]

        def wls(wt):
            a = jnp.einsum("l,li,lj->ij", wt, nrm, nrm)
            b = jnp.einsum("l,li,l->i", wt, nrm, jnp.sum(nrm * stations, -1))
            x, ok = _solve2(a, b)
            return jnp.where(ok, x, centroid)

        p1 = wls(w_theta)
        r1, _ = _ranges(stations, p1)
        p0 = wls(w_theta / r1 ** 2)
        p, cost = gauss_newton(residual, weight, p0, n_iter)
        ok = jnp.isfinite(cost) & _in_bounds(p, bounds, 0.0)
        return p, jnp.where(ok, cost, jnp.inf)

    ps, costs = jax.vmap(candidate)(signs)
    return ps[jnp.argmin(costs)]


def chan_tdoa(stations: Array, rdiff: Array, cov: Array, ref: int = 0) -> Tuple[Array, Array]:
    """Chan & Ho (1994) closed-form TDOA position, 2-D.  -> (candidates [2, 2] m, valid [2]).

    stations [L, 2] m; rdiff [L-1] m, r_i - r_ref for the other stations in order; cov [L-1, L-1]
    m^2, their covariance. With p_i relative to the reference, K_i = ||p_i||^2 and r_1 the
    reference range, each difference gives the linear equation
        r_i1^2 - K_i + K_1 = -2 x_i1 x - 2 y_i1 y - 2 r_i1 r_1.
    L >= 4 (three unknowns x, y, r_1): stage 1 WLS with Psi = B Q B (B = diag of the ranges, from
    a first pass weighted by Q^-1), stage 2 WLS on ((x - x_1)^2, (y - y_1)^2) with
    r_1^2 = (x - x_1)^2 + (y - y_1)^2, signs from stage 1. Both candidates are this solution.
    L = 3: p = alpha + beta r_1 from the two equations and the quadratic
    r_1^2 = ||alpha + beta r_1 - p_1||^2; its two roots are the candidates (valid where real, >= 0).
    """
    L = stations.shape[0]
    others = jnp.array([i for i in range(L) if i != ref])
    p1 = stations[ref]
    rel = stations[others] - p1  # [L-1, 2], the reference at the origin
    k = jnp.sum(rel * rel, -1)
    h = 0.5 * (rdiff ** 2 - k)  # K_1 = 0 in the shifted frame
    dtype = stations.dtype
    if L == 3:
        g2 = -rel  # [2, 2]: g2 @ (x, y) = h + r_i1 r_1
        inv_ok = jnp.abs(jnp.linalg.det(g2)) > 1e-12 * jnp.max(jnp.abs(g2)) ** 2
        g2s = jnp.where(inv_ok, g2, jnp.eye(2, dtype=dtype))
        alpha = jnp.linalg.solve(g2s, h)
        beta = jnp.linalg.solve(g2s, rdiff)
        qa, qb, qc = beta @ beta - 1.0, 2 * alpha @ beta, alpha @ alpha
        disc = qb * qb - 4 * qa * qc
        sq = jnp.sqrt(jnp.maximum(disc, 0.0))
        lin = jnp.abs(qa) < 1e-12
        qa_s = jnp.where(lin, 1.0, qa)
        roots = jnp.where(lin, jnp.stack([-qc / jnp.where(qb == 0, 1.0, qb)] * 2),
                          jnp.stack([(-qb + sq) / (2 * qa_s), (-qb - sq) / (2 * qa_s)]))
        valid = inv_ok & (disc >= 0) & (roots >= 0)
        cands = alpha[None] + roots[:, None] * beta[None] + p1
        return cands, valid
    g = -jnp.concatenate([rel, rdiff[:, None]], 1)  # [L-1, 3]

    def wls(wmat):
        a = g.T @ wmat @ g
        return jnp.linalg.solve(a, g.T @ wmat @ h), a

    eps = 1e-12 * jnp.trace(cov) / cov.shape[0]
    z, _ = wls(jnp.linalg.inv(cov))
    r_i = jnp.sqrt(jnp.sum((z[None, :2] - rel) ** 2, -1))  # ranges of the other stations
    psi = r_i[:, None] * cov * r_i[None, :] + eps * jnp.eye(L - 1, dtype=dtype)
    z, a = wls(jnp.linalg.inv(psi))
    cov_z = jnp.linalg.inv(a)
    hp = z ** 2
    gp = jnp.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], dtype)
    bp = jnp.diag(z)
    psi_p = 4 * bp @ cov_z @ bp
    psi_p = psi_p + (1e-12 * jnp.trace(psi_p) + jnp.finfo(dtype).tiny) * jnp.eye(3, dtype=dtype)
    wp = jnp.linalg.inv(psi_p)
    zp = jnp.linalg.solve(gp.T @ wp @ gp, gp.T @ wp @ hp)
    sol = jnp.sign(z[:2]) * jnp.sqrt(jnp.abs(zp)) + p1
    sol = jnp.where(jnp.all(jnp.isfinite(sol)), sol, z[:2] + p1)
    return jnp.stack([sol, sol]), jnp.array([True, True])


def tdoa_fix(stations: Array, delays: Array, delay_info: Array, *, period: float | Array | None = None, ref: int = 0,
             bounds: Bounds | None = None, n_iter: int = 12) -> Array:
    """Position from per-station arrival times (any common offset t0 cancels).  -> [2] m.

    stations [L, 2] m (L >= 3); delays [L] s, each known modulo ``period`` (1/df; None: not
    wrapped); delay_info [L] 1/s^2, their Fisher information. Range differences
    d_i = c (tau_i - tau_ref) have covariance Q = c^2 (var_ref 1 1^T + diag(var_i)). Each d_i
    wrapped into [-c period / 2, c period / 2) and its alias one period away (kept only if
    |d_i| <= ||p_i - p_ref|| + 5 std) give 2^(L-1) combinations; for each, :func:`chan_tdoa`
    and Gauss-Newton on sum (d - (r_i - r_ref))^T Q^-1 (...); the best fit (inside ``bounds``,
    if given) wins.
    """
    L = stations.shape[0]
    if L < 3:
        raise ValueError(f"stations: a 2-D TDOA fix needs at least 3 stations, got {L}")
    others = np.array([i for i in range(L) if i != ref])
    var = 1.0 / delay_info
    q = SPEED_OF_LIGHT ** 2 * (var[ref] + jnp.diag(var[others]))
    q_inv = jnp.linalg.inv(q)
    d = SPEED_OF_LIGHT * (delays[others] - delays[ref])
    baseline = jnp.sqrt(jnp.sum((stations[others] - stations[ref]) ** 2, -1))
    slack = 5 * jnp.sqrt(jnp.diag(q)) + 1e-6
    if period is None:
        alts = d[None, :]
        combos = jnp.zeros((1, L - 1), jnp.int32)
    else:
        span = SPEED_OF_LIGHT * period
        dw = _wrap_centred(d, span)
        alts = jnp.stack([dw, dw - jnp.sign(dw) * span])  # [2, L-1]
        combos = jnp.asarray(np.array(list(itertools.product((0, 1), repeat=L - 1))), jnp.int32)
    cols = jnp.arange(L - 1)

    def fit(combo):
        dc = alts[combo, cols]
        feasible = jnp.all(jnp.abs(dc) <= baseline + slack)

        def residual(p):
            r, _ = _ranges(stations, p)
            return dc - (r[others] - r[ref])

        cands, valid = chan_tdoa(stations, dc, q, ref)
        ps, costs = jax.vmap(lambda p0: gauss_newton(residual, q_inv, p0, n_iter))(cands)
        costs = jnp.where(valid & feasible & jax.vmap(lambda p: _in_bounds(p, bounds, 0.0))(ps)
                          & jnp.isfinite(costs), costs, jnp.inf)
        return ps, costs

    ps, costs = jax.vmap(fit)(combos)  # [C, 2, 2], [C, 2]
    ps, costs = ps.reshape(-1, 2), costs.reshape(-1)
    # Several candidates can fit exactly (L = 3 has two hyperbola intersections): among those
    # within chi-square 1 of the best, prefer the one nearest the stations' centroid.
    best = jnp.min(costs)
    near = costs <= best + 1.0
    dist = jnp.sum((ps - jnp.mean(stations, 0)) ** 2, -1)
    return ps[jnp.argmin(jnp.where(near, dist, jnp.inf))]


def toa_bearing_fix(stations: Array, array_angles: Array, delays: Array, delay_info: Array, cosines: Array,
                    cosine_info: Array, *, period: float | Array | None = None, bounds: Bounds | None = None,
                    n_iter: int = 12) -> Array:
    """Position from absolute arrival times and direction cosines (known transmit time).  -> [2] m.

    stations [L, 2] m (L >= 3); delays [L] s (t0 = 0: tau_l = r_l / c), each known modulo
    ``period`` (1/df; None: not wrapped), with Fisher information delay_info [L] 1/s^2; cosines
    [L] (c_l = u_l . e_l) with information cosine_info [L]. Gauss-Newton on
        sum_l delay_info_l / c^2 rho_l(p)^2 + sum_l cosine_info_l (c_l - u_l . e_l(p))^2,
    rho_l = c tau_l - r_l(p) wrapped into [-c period / 2, c period / 2), from two starts: the
    linear least-squares range (spherical) intersection, r_l^2 = ||p - p_l||^2 differenced
    against station 0 and weighted by the delay information, and bearing triangulation
    (:func:`triangulate`). The lower final cost (inside ``bounds``, if given) wins. Each
    station's data inform p only through (tau_l, c_l), whose information is block-diagonal
    (the bearing phase is orthogonal to the delay), so this fix is asymptotically efficient for
    the dpd system.
    """
    L = stations.shape[0]
    if L < 3:
        raise ValueError(f"stations: a 2-D range-intersection start needs at least 3 stations, got {L}")
    axis = jnp.stack([jnp.cos(array_angles), jnp.sin(array_angles)], -1)
    rng_m = SPEED_OF_LIGHT * delays
    span = None if period is None else SPEED_OF_LIGHT * period
    wrap = (lambda x: x) if span is None else functools.partial(_wrap_centred, span=span)

    def residual(p):
        r, e = _ranges(stations, p)
        return jnp.concatenate([wrap(rng_m - r), cosines - jnp.sum(axis * e, -1)])

    weight = jnp.diag(jnp.concatenate([delay_info / SPEED_OF_LIGHT ** 2, cosine_info]))
    # Spherical intersection: 2 (p_l - p_0) . p = |p_l|^2 - |p_0|^2 - r_l^2 + r_0^2, l = 1..L-1.
    k = jnp.sum(stations * stations, -1)
    a = 2 * (stations[1:] - stations[0])
    b = k[1:] - k[0] - rng_m[1:] ** 2 + rng_m[0] ** 2
    w = delay_info[1:] / jnp.maximum(rng_m[1:], 1.0) ** 2
    p_lin, ok = _solve2(jnp.einsum("l,li,lj->ij", w, a, a), jnp.einsum("l,li,l->i", w, a, b))
    p_lin = jnp.where(ok, p_lin, jnp.mean(stations, 0))
    p_tri = triangulate(stations, array_angles, cosines, cosine_info, bounds=bounds, n_iter=n_iter)
    ps, costs = jax.vmap(lambda p0: gauss_newton(residual, weight, p0, n_iter))(jnp.stack([p_lin, p_tri]))
    costs = jnp.where(jnp.isfinite(costs) & jax.vmap(lambda p: _in_bounds(p, bounds, 0.0))(ps), costs, jnp.inf)
    return ps[jnp.argmin(costs)]


# ---------------------------------------------------------------------------------------
# END-TO-END TWO-STEP ESTIMATORS
# ---------------------------------------------------------------------------------------
def estimate_aoa_two_step(z: Array, scenario: Scenario, *, bounds: Bounds | None = None) -> Array:
    """Bearing-only two-step fix from the aoa model's snapshots z [L, N, M].  -> [2] m.

    Per-station ML cosines (:func:`station_cosines`) with their Gaussian-model information,
    then :func:`triangulate`. Reads stations, axes, noise_var and array constants only.
    """
    cov = covariance_from_snapshots(z)
    c = station_cosines(cov, scenario)
    return triangulate(scenario.stations, scenario.array_angles, c, cosine_information(cov, c, scenario, "snapshots"),
                       bounds=bounds)


def estimate_bearing_two_step(u: Array, scenario: Scenario, *, bounds: Bounds | None = None) -> Array:
    """Bearing triangulation from the eq. 12 statistic u [L, J, M] (dpd data).  -> [2] m."""
    cov = covariance_from_statistic(u, scenario)
    c = station_cosines(cov, scenario)
    return triangulate(scenario.stations, scenario.array_angles, c, cosine_information(cov, c, scenario, "statistic"),
                       bounds=bounds)


def estimate_tdoa_two_step(u: Array, scenario: Scenario, *, bounds: Bounds | None = None, ref: int = 0) -> Array:
    """TDOA two-step fix from the eq. 12 statistic u [L, J, M] (dpd or dpd_unknown_t0 data).  -> [2] m.

    Per-station delays (:func:`station_delays`, modulo 1/df) then :func:`tdoa_fix`. Uniform bins.
    """
    tau, info = station_delays(u, scenario)
    period = 1.0 / (scenario.freqs[1] - scenario.freqs[0])
    return tdoa_fix(scenario.stations, tau, info, period=period, ref=ref, bounds=bounds)


def estimate_toa_two_step(u: Array, scenario: Scenario, *, bounds: Bounds | None = None) -> Array:
    """TOA + bearing two-step fix from the eq. 12 statistic u [L, J, M] (dpd data, known t0).  -> [2] m.

    Per-station delays (:func:`station_delays`, modulo 1/df) and direction cosines
    (:func:`station_cosines`), each with its information, then :func:`toa_bearing_fix`. Uniform bins.
    """
    tau, tau_info = station_delays(u, scenario)
    cov = covariance_from_statistic(u, scenario)
    c = station_cosines(cov, scenario)
    period = 1.0 / (scenario.freqs[1] - scenario.freqs[0])
    return toa_bearing_fix(scenario.stations, scenario.array_angles, tau, tau_info, c,
                           cosine_information(cov, c, scenario, "statistic"), period=period, bounds=bounds)


__all__ = ["covariance_from_statistic", "covariance_from_snapshots", "beam_power", "station_cosines",
           "cosine_information", "station_delays", "gauss_newton", "triangulate", "chan_tdoa", "tdoa_fix",
           "toa_bearing_fix", "estimate_aoa_two_step", "estimate_bearing_two_step", "estimate_tdoa_two_step",
           "estimate_toa_two_step"]
