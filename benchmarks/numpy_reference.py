"""Reference NumPy/SciPy implementations: the baselines the benchmarks measure dpdjax against.

Written the straightforward way, in float64, independently of dpdjax's code, from the design in
docs/design.md §2-4, §6:

* :func:`crlb_eq15` — the corrected eq. 15 with explicit matrices, rows ordered (j, l, m):
  Gamma, H, W_bar, A_bar, D_bar, the projector P_perp = I - A_bar A_bar^+, Omega, and
  CRLB = (1/2K) [Re(Omega^H Omega)]^-1. Diagonal matrices (Gamma, dGamma, W_bar) are kept as
  their diagonals and applied as row scalings, the same products without O(N^2) dense
  diagonals; everything else (H, I_2 (x) H, I_2 (x) b, the N x N projector) is built
  explicitly, N = JLM.
* :func:`scenario_from_world` — the world's geometry-dependent fields (array axes broadside
  to the map centre, free-space gains, the low-SNR noise field), so a bound is a function of
  the station positions alone and :func:`bound_gradient_fd` can difference it.
* :func:`dpd_cost` — the direct eq. 14 sum over bins; :func:`estimate` — brute-force grid
  search followed by ``scipy.optimize.minimize`` on the negative cost.

Nothing here imports jax; :func:`from_scenario` / :func:`from_world` only read arrays.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
from typing import NamedTuple, Tuple

import numpy as np
from scipy import optimize

SPEED_OF_LIGHT = 299_792_458.0  # m/s

Bounds = Tuple[Tuple[float, float], Tuple[float, float]]


class NpScenario(NamedTuple):
    """One geometry in NumPy (float64 / complex128); fields as in ``dpdjax.physics.Scenario``.

    stations [L, 2] m; array_angles [L] rad; emitter [2] m; freqs [J] Hz; waveform [J, K];
    gains [L] complex; noise_var [L]; carrier_hz; n_elements (M).
    """

    stations: np.ndarray
    array_angles: np.ndarray
    emitter: np.ndarray
    freqs: np.ndarray
    waveform: np.ndarray
    gains: np.ndarray
    noise_var: np.ndarray
    carrier_hz: float
    n_elements: int


class NpWorld(NamedTuple):
    """The map's fields in NumPy; see ``dpdjax.physics.World``."""

    emitter: np.ndarray
    region_centres: np.ndarray
    region_scales: np.ndarray
    region_angles: np.ndarray
    region_db: np.ndarray
    freqs: np.ndarray
    waveform: np.ndarray
    snr_db: float
    ref_distance: float
    carrier_hz: float
    n_elements: int
    extent: float = 10_000.0
    forbidden_radius: float = 1_000.0


def from_scenario(sc) -> NpScenario:
    """Copy any object with Scenario's fields into float64 NumPy."""
    f = lambda x: np.asarray(x, np.float64)
    c = lambda x: np.asarray(x, np.complex128)
    return NpScenario(stations=f(sc.stations), array_angles=f(sc.array_angles), emitter=f(sc.emitter),
                      freqs=f(sc.freqs), waveform=c(sc.waveform), gains=c(sc.gains), noise_var=f(sc.noise_var),
                      carrier_hz=float(sc.carrier_hz), n_elements=int(sc.n_elements))


def from_world(world) -> NpWorld:
    """Copy any object with World's fields into float64 NumPy."""
    f = lambda x: np.asarray(x, np.float64)
    return NpWorld(emitter=f(world.emitter), region_centres=f(world.region_centres),
                   region_scales=f(world.region_scales), region_angles=f(world.region_angles),
                   region_db=f(world.region_db), freqs=f(world.freqs),
                   waveform=np.asarray(world.waveform, np.complex128), snr_db=float(world.snr_db),
                   ref_distance=float(world.ref_distance), carrier_hz=float(world.carrier_hz),
                   n_elements=int(world.n_elements), extent=float(world.extent),
                   forbidden_radius=float(world.forbidden_radius))


# ---------------------------------------------------------------------------------------
# WORLD AND SIGNAL MODEL (docs/design.md §1, §2 and §6)
# ---------------------------------------------------------------------------------------
def element_offsets(n_elements: int, carrier_hz: float) -> np.ndarray:
    """d_m = (m - (M-1)/2) lambda_c / 2.  [M] m."""
    return (np.arange(n_elements) - (n_elements - 1) / 2.0) * (SPEED_OF_LIGHT / carrier_hz) / 2.0


def scenario_from_world(world: NpWorld, stations: np.ndarray) -> NpScenario:
    """The scenario of stations [L, 2] m in ``world``: axes, gains and noise from positions."""
    stations = np.asarray(stations, np.float64)
    to_centre = -stations
    angles = np.arctan2(to_centre[:, 1], to_centre[:, 0]) + np.pi / 2  # broadside to the map centre
    lam = SPEED_OF_LIGHT / world.carrier_hz
    r = np.maximum(np.linalg.norm(stations - world.emitter, axis=1), lam)
    kappa = 2 * np.pi / lam
    gains = 10.0 ** (world.snr_db / 20.0) * world.ref_distance / r * np.exp(-1j * kappa * r)
    rel = stations[:, None, :] - world.region_centres[None]  # [L, R, 2]
    c, s = np.cos(world.region_angles), np.sin(world.region_angles)
    u = rel[..., 0] * c + rel[..., 1] * s
    v = -rel[..., 0] * s + rel[..., 1] * c
    q = (u / world.region_scales[:, 0]) ** 2 + (v / world.region_scales[:, 1]) ** 2
    noise_db = np.sum(world.region_db * np.exp(-0.5 * q), axis=1)
    return NpScenario(stations=stations, array_angles=angles, emitter=world.emitter, freqs=world.freqs,
                      waveform=world.waveform, gains=gains, noise_var=10.0 ** (noise_db / 10.0),
                      carrier_hz=world.carrier_hz, n_elements=world.n_elements)


def response(sc: NpScenario, point: np.ndarray) -> np.ndarray:
    """gamma_l(j, m) = a_l(p)[m] exp(-i w_j tau_l(p)).  [L, J, M] complex."""
    diff = point[None, :] - sc.stations  # [L, 2]
    r = np.linalg.norm(diff, axis=1)
    e = diff / r[:, None]
    axis = np.stack([np.cos(sc.array_angles), np.sin(sc.array_angles)], 1)
    cos_t = np.sum(axis * e, 1)
    kappa = 2 * np.pi * sc.carrier_hz / SPEED_OF_LIGHT
    d = element_offsets(sc.n_elements, sc.carrier_hz)
    steer = np.exp(1j * kappa * cos_t[:, None] * d[None, :])  # [L, M]
    delay = np.exp(-1j * 2 * np.pi * sc.freqs[None, :] * (r / SPEED_OF_LIGHT)[:, None])  # [L, J]
    return delay[:, :, None] * steer[:, None, :]


def response_gradient(sc: NpScenario, point: np.ndarray) -> np.ndarray:
    """d gamma_l(j, m) / d p = i gamma [kappa d_m grad(cos theta_l) - (w_j / c) e_l].  [2, L, J, M]."""
    gam = response(sc, point)
    diff = point[None, :] - sc.stations
    r = np.linalg.norm(diff, axis=1)
    e = diff / r[:, None]  # [L, 2]
    axis = np.stack([np.cos(sc.array_angles), np.sin(sc.array_angles)], 1)
    cos_t = np.sum(axis * e, 1)
    grad_cos = (axis - cos_t[:, None] * e) / r[:, None]  # [L, 2]
    kappa = 2 * np.pi * sc.carrier_hz / SPEED_OF_LIGHT
    d = element_offsets(sc.n_elements, sc.carrier_hz)
    w = 2 * np.pi * sc.freqs
    out = np.empty((2,) + gam.shape, np.complex128)
    for c in range(2):
        dphase = (kappa * grad_cos[:, c, None, None] * d[None, None, :]
                  - (w[None, :, None] / SPEED_OF_LIGHT) * e[:, c, None, None])
        out[c] = 1j * gam * dphase
    return out


# ---------------------------------------------------------------------------------------
# EQ. 15, CORRECTED (docs/design.md §4)
# ---------------------------------------------------------------------------------------
def _rows_jlm(x: np.ndarray) -> np.ndarray:
    """[L, J, M] -> [J*L*M], rows ordered (j, l, m)."""
    return np.transpose(x, (1, 0, 2)).ravel()


def crlb_eq15(sc: NpScenario) -> np.ndarray:
    """The CRLB on the emitter position by the corrected eq. 15.  -> [2, 2] m^2.

        Gamma(j) = diag(a_l exp(-i w_j tau_l)) stacked over (l, m);  H = I_L (x) 1_M (per bin)
        W = diag(sigma_1^2..sigma_L^2) (x) I_M;  G = diag(S_j / K);  W_bar = G^-1 (x) W
        A_bar = W_bar^-1/2 Gamma H                               [N, L],  N = J L M
        D_bar = W_bar^-1/2 [dGamma/dx, dGamma/dy] (I_2 (x) H)     [N, 2L]
        P_perp = I_N - A_bar A_bar^+
        Omega = P_perp D_bar (I_2 (x) b)                          [N, 2]
        CRLB = (1 / 2K) [Re(Omega^H Omega)]^-1
    """
    L, J, K, M = sc.stations.shape[0], sc.freqs.shape[0], sc.waveform.shape[1], sc.n_elements
    n = J * L * M
    s_j = np.sum(np.abs(sc.waveform) ** 2, axis=1)
    gamma_diag = _rows_jlm(response(sc, sc.emitter))  # diag of Gamma, all bins
    dgam = response_gradient(sc, sc.emitter)
    dgamma_diag = [_rows_jlm(dgam[0]), _rows_jlm(dgam[1])]
    # H over all bins: each bin's block is I_L (x) 1_M.
    h = np.kron(np.ones((J, 1)), np.kron(np.eye(L), np.ones((M, 1))))  # [N, L]
    # W = diag(sigma^2) (x) I_M and G = diag(S_j / K) are diagonal, so W_bar = G^-1 (x) W is the
    # diagonal matrix whose diagonal is the Kronecker product of their diagonals.
    w_diag = np.kron(sc.noise_var, np.ones(M))  # [LM]
    g_diag = s_j / K  # [J]
    w_bar_diag = np.kron(1.0 / g_diag, w_diag)  # [N]
    w_bar_inv_sqrt = 1.0 / np.sqrt(w_bar_diag)
    a_bar = (w_bar_inv_sqrt * gamma_diag)[:, None] * h  # W_bar^-1/2 Gamma H
    # [dGamma/dx, dGamma/dy] is [N, 2N] (two diagonal blocks side by side), so its product with
    # I_2 (x) H = blockdiag(H, H) is dGamma/dx (upper block) + dGamma/dy (lower block), each a
    # row scaling.
    i2_h = np.kron(np.eye(2), h)  # [2N, 2L]
    d_bar = w_bar_inv_sqrt[:, None] * (dgamma_diag[0][:, None] * i2_h[:n] + dgamma_diag[1][:, None] * i2_h[n:])
    p_perp = np.eye(n) - a_bar @ np.linalg.pinv(a_bar)
    i2_b = np.kron(np.eye(2), sc.gains[:, None])  # [2L, 2]
    omega = p_perp @ d_bar @ i2_b
    return np.linalg.inv(np.real(omega.conj().T @ omega)) / (2 * K)


def error_bound_eq15(sc: NpScenario) -> float:
    """sqrt(trace CRLB) by eq. 15, m."""
    return float(np.sqrt(np.trace(crlb_eq15(sc))))


def bound_of_stations(world: NpWorld, stations: np.ndarray) -> float:
    """Error bound of stations [L, 2] m in ``world`` (eq. 15), m."""
    return error_bound_eq15(scenario_from_world(world, stations))


def bound_gradient_fd(world: NpWorld, stations: np.ndarray, step: float = 0.01) -> np.ndarray:
    """Central-difference gradient of :func:`bound_of_stations` w.r.t. stations: 4L eq. 15 calls.  [L, 2] m/m."""
    stations = np.asarray(stations, np.float64)
    grad = np.empty_like(stations)
    for idx in np.ndindex(*stations.shape):
        plus, minus = stations.copy(), stations.copy()
        plus[idx] += step
        minus[idx] -= step
        grad[idx] = (bound_of_stations(world, plus) - bound_of_stations(world, minus)) / (2 * step)
    return grad


# ---------------------------------------------------------------------------------------
# DPD, EQ. 12-14 (docs/design.md §3)
# ---------------------------------------------------------------------------------------
def dpd_statistic(z: np.ndarray, sc: NpScenario) -> np.ndarray:
    """u_l(j) = sum_k conj(s(j,k)) z_l(j,k) / S_j.  z [L, J, K, M] -> [L, J, M]."""
    s = sc.waveform
    return np.einsum("jk,ljkm->ljm", np.conj(s), z) / np.sum(np.abs(s) ** 2, axis=1)[None, :, None]


def cost_from_statistic(u: np.ndarray, sc: NpScenario, points: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """C(p) = sum_l sigma_l^-2 |sum_j S_j exp(+i w_j tau_l(p)) a_l(p)^H u_l(j)|^2 at points [G, 2] -> [G]."""
    points = np.atleast_2d(np.asarray(points, np.float64))
    s_j = np.sum(np.abs(sc.waveform) ** 2, axis=1)
    kappa = 2 * np.pi * sc.carrier_hz / SPEED_OF_LIGHT
    d = element_offsets(sc.n_elements, sc.carrier_hz)
    axis = np.stack([np.cos(sc.array_angles), np.sin(sc.array_angles)], 1)
    weighted = u * s_j[None, :, None]  # S_j u_l(j)  [L, J, M]
    out = np.empty(points.shape[0])
    for start in range(0, points.shape[0], chunk):
        p = points[start:start + chunk]
        diff = p[:, None, :] - sc.stations[None]  # [G, L, 2]
        r = np.linalg.norm(diff, axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            cos_t = np.where(r > 0, np.sum(diff * axis[None], -1) / r, 0.0)  # a grid point on a station
        steer_conj = np.exp(-1j * kappa * cos_t[..., None] * d)  # conj(a_l(p)) [G, L, M]
        phase = np.exp(1j * 2 * np.pi * (r / SPEED_OF_LIGHT)[..., None] * sc.freqs)  # [G, L, J]
        beam = np.einsum("glj,glm,ljm->gl", phase, steer_conj, weighted, optimize=True)
        out[start:start + chunk] = np.sum(np.abs(beam) ** 2 / sc.noise_var, axis=-1)
    return out


def dpd_cost(z: np.ndarray, sc: NpScenario, points: np.ndarray) -> np.ndarray:
    """The corrected eq. 14 cost of observations z [L, J, K, M] at points [G, 2] -> [G]."""
    return cost_from_statistic(dpd_statistic(z, sc), sc, points)


def grid_points(bounds: Bounds, resolution: float) -> np.ndarray:
    """The regular grid over ``bounds`` with spacing <= ``resolution`` (x-major).  [G, 2] m."""
    (x0, x1), (y0, y1) = bounds
    nx = int(math.ceil((x1 - x0) / resolution - 1e-9)) + 1
    ny = int(math.ceil((y1 - y0) / resolution - 1e-9)) + 1
    gx, gy = np.meshgrid(np.linspace(x0, x1, nx), np.linspace(y0, y1, ny), indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], -1)


def estimate(z: np.ndarray, sc: NpScenario, *, bounds: Bounds, resolution: float = 100.0,
             method: str = "Nelder-Mead", xatol: float = 1e-4) -> np.ndarray:
    """Brute-force eq. 14 grid search, then ``scipy.optimize.minimize`` of -C / C(p0) from the best point.  [2] m."""
    u = dpd_statistic(z, sc)
    pts = grid_points(bounds, resolution)
    cost = cost_from_statistic(u, sc, pts)
    p0 = pts[np.argmax(cost)]
    c0 = cost.max()
    fun = lambda p: -cost_from_statistic(u, sc, p[None])[0] / c0
    simplex = p0 + np.array([[0.0, 0.0], [resolution / 2, 0.0], [0.0, resolution / 2]])
    opts = dict(xatol=xatol, fatol=1e-12, initial_simplex=simplex, maxiter=2000) if method == "Nelder-Mead" else {}
    res = optimize.minimize(fun, p0, method=method, bounds=list(bounds), options=opts)
    return np.asarray(res.x)


# =======================================================================================
# SAME-ALGORITHM BASELINES
# =======================================================================================
# The functions below implement the algorithms dpdjax itself uses (not the textbook ones
# above), vectorised over a batch in NumPy, float64: the closed-form Fisher information of
# docs/design.md §4, the FFT delay table + trust-region Newton estimator of §3 and one step of
# the environment of §6. They are what a careful NumPy user would write from the design; the
# benchmark rows "*_numpy_same" time dpdjax against them.

MIN_RANGE = 1e-3  # m; docs/design.md §4, "The scalar"


def _world_fields(world: NpWorld, stations: np.ndarray):
    """The world's geometry-dependent fields of stations [..., L, 2] m, as :func:`scenario_from_world`
    computes them (broadcast over leading axes): (array_angles [..., L], gains [..., L] complex,
    noise_var [..., L], noise_db [..., L])."""
    x, y = stations[..., 0], stations[..., 1]
    at_centre = (x == 0) & (y == 0)  # the axis rule's guard: broadside to +x (dpdjax.physics.broadside_angles)
    angles = np.arctan2(np.where(at_centre, 0.0, -y), np.where(at_centre, 1.0, -x)) + np.pi / 2
    lam = SPEED_OF_LIGHT / world.carrier_hz
    r = np.maximum(np.hypot(x - world.emitter[0], y - world.emitter[1]), lam)
    kappa = 2 * np.pi / lam
    gains = 10.0 ** (world.snr_db / 20.0) * world.ref_distance / r * np.exp(-1j * kappa * r)
    relx = x[..., None] - world.region_centres[:, 0]  # [..., L, R]
    rely = y[..., None] - world.region_centres[:, 1]
    c, s = np.cos(world.region_angles), np.sin(world.region_angles)
    u = relx * c + rely * s
    v = -relx * s + rely * c
    q = (u / world.region_scales[:, 0]) ** 2 + (v / world.region_scales[:, 1]) ** 2
    noise_db = np.sum(world.region_db * np.exp(-0.5 * q), axis=-1)
    return angles, gains, 10.0 ** (noise_db / 10.0), noise_db


def waveform_constants(waveform: np.ndarray, freqs: np.ndarray) -> Tuple[float, float]:
    """(S, B2): total energy sum_jk |s|^2 and the S_j-weighted rms angular bandwidth^2 (rad^2/s^2)."""
    s_j = np.sum(np.abs(waveform) ** 2, axis=-1)
    total = np.sum(s_j)
    w = 2 * np.pi * (freqs - np.mean(freqs))
    w_bar = np.sum(s_j * w) / total
    return total, np.sum(s_j * (w - w_bar) ** 2) / total


def error_bounds_from_fields(stations: np.ndarray, array_angles: np.ndarray, gains: np.ndarray,
                             noise_var: np.ndarray, emitter: np.ndarray, *, waveform: np.ndarray,
                             freqs: np.ndarray, n_elements: int, carrier_hz: float) -> np.ndarray:
    """sqrt(trace F^-1) with F the closed-form Fisher information (docs/design.md §4), batched.

        F = sum_l eta_l [kappa^2 D2 sin^2(gamma_l) / r_l^2 e_perp e_perp^T + M B2 / c^2 e e^T],
        eta_l = 2 |b_l|^2 S / sigma_l^2,

    stations [..., L, 2], array_angles / gains / noise_var [..., L], emitter [2] -> [...] m;
    +inf where F is singular (det <= 1e-12 tr^2 or tr <= 0), as dpdjax's float64 path.
    """
    energy, b2 = waveform_constants(waveform, freqs)
    dx, dy = emitter[0] - stations[..., 0], emitter[1] - stations[..., 1]
    r0 = np.hypot(dx, dy)
    pos = r0 > 0
    r_div = np.where(pos, r0, 1.0)
    ex, ey = np.where(pos, dx / r_div, 1.0), np.where(pos, dy / r_div, 0.0)
    r = np.maximum(r0, MIN_RANGE)
    sin_g = -np.cos(array_angles) * ey + np.sin(array_angles) * ex  # axis . e_perp, e_perp = (-ey, ex)
    d = element_offsets(n_elements, carrier_hz)
    kappa = 2 * np.pi * carrier_hz / SPEED_OF_LIGHT
    eta = 2 * (gains.real ** 2 + gains.imag ** 2) * energy / noise_var
    bearing = eta * kappa ** 2 * np.sum(d ** 2) * sin_g ** 2 / r ** 2
    rng = eta * n_elements * b2 / SPEED_OF_LIGHT ** 2
    f00 = np.sum(bearing * ey * ey + rng * ex * ex, axis=-1)
    f11 = np.sum(bearing * ex * ex + rng * ey * ey, axis=-1)
    f01 = np.sum((rng - bearing) * ex * ey, axis=-1)
    det = f00 * f11 - f01 * f01
    tr = f00 + f11
    ok = (det > 1e-12 * tr ** 2) & (tr > 0)
    return np.where(ok, np.sqrt(np.where(ok, tr / np.where(ok, det, 1.0), 1.0)), np.inf)


def error_bounds_closed_form(world: NpWorld, stations: np.ndarray) -> np.ndarray:
    """Closed-form error bounds of station geometries [G, L, 2] m in ``world`` (no Python loop).  -> [G] m.

    The world's fields (axes broadside to the centre, free-space gains, the noise field) as
    :func:`scenario_from_world`, the waveform sums computed here, then
    :func:`error_bounds_from_fields`: dpdjax's ``error_bound(world.scenario(s))`` per geometry.
    """
    stations = np.asarray(stations, np.float64)
    angles, gains, noise_var, _ = _world_fields(world, stations)
    return error_bounds_from_fields(stations, angles, gains, noise_var, world.emitter, waveform=world.waveform,
                                    freqs=world.freqs, n_elements=world.n_elements, carrier_hz=world.carrier_hz)


def error_bounds_direct(world: NpWorld, stations: np.ndarray, dtype=np.float64) -> np.ndarray:
    """:func:`error_bounds_closed_form` with the arithmetic of ``dpdjax.crlb.error_bounds``: the
    noise field's bumps as quadratic forms in (x - c_r, y - c_r) (no division per point), the
    per-station terms as rational functions of the coordinates (no square root, no gain phase,
    no angle trigonometry), the same guards; laid out as NumPy runs best, the stations and
    geometries as [L, G] arrays (the regions' intermediate [R, L, G]), in-place updates where
    they save a temporary.  stations [G, L, 2] m -> [G] m. ``dtype``: float64 (the baseline) or
    float32."""
    st = np.asarray(stations, dtype)
    x, y = np.ascontiguousarray(st[..., 0].T), np.ascontiguousarray(st[..., 1].T)  # [L, G]
    col = lambda a: np.asarray(a, dtype).reshape((-1, 1, 1))
    c, s = np.cos(world.region_angles), np.sin(world.region_angles)
    i1, i2 = 1.0 / world.region_scales[:, 0] ** 2, 1.0 / world.region_scales[:, 1] ** 2
    qa, qb, qc = col(-0.5 * (c * c * i1 + s * s * i2)), col(-(c * s * (i1 - i2))), col(-0.5 * (s * s * i1 + c * c * i2))
    rx, ry = x - col(world.region_centres[:, 0]), y - col(world.region_centres[:, 1])  # [R, L, G]
    e = qa * rx
    e += qb * ry
    e *= rx
    ry *= ry
    ry *= qc
    e += ry
    np.exp(e, out=e)
    e *= col(world.region_db)
    inv_noise_var = np.exp(e.sum(0) * float(-np.log(10.0) / 10.0))  # 1 / sigma^2, [L, G]
    dx, dy = float(world.emitter[0]) - x, float(world.emitter[1]) - y  # Python floats keep ``dtype``
    sq = dx * dx + dy * dy
    on = sq > 0
    dx, dy = np.where(on, dx, 1.0), np.where(on, dy, 0.0)
    inv_sq = np.where(on, sq, 1.0)
    np.divide(1.0, inv_sq, out=inv_sq)
    lam = SPEED_OF_LIGHT / world.carrier_hz
    inv_gain_range = np.where(on, np.minimum(inv_sq, 1.0 / lam ** 2), 1.0 / lam ** 2)
    inv_bearing_range = np.where(on, np.minimum(inv_sq, 1.0 / MIN_RANGE ** 2), 1.0 / MIN_RANGE ** 2)
    p2 = x * x + y * y
    off = p2 > 0
    px, py, p2 = np.where(off, x, -1.0), np.where(off, y, 0.0), np.where(off, p2, 1.0)
    pd = px * dx
    pd += py * dy
    sin2 = pd / p2
    pd *= inv_sq
    sin2 *= pd
    energy, b2 = (float(v) for v in waveform_constants(world.waveform, world.freqs))
    d = element_offsets(world.n_elements, world.carrier_hz)
    kappa = 2 * np.pi * world.carrier_hz / SPEED_OF_LIGHT
    scale = 2 * energy * float(10.0 ** (world.snr_db / 20.0) * world.ref_distance) ** 2
    ranging = inv_noise_var  # becomes eta / q_d
    ranging *= inv_gain_range
    ranging *= inv_sq
    ranging *= scale
    bearing = sin2
    bearing *= inv_bearing_range
    bearing *= ranging
    bearing *= float(kappa ** 2 * np.sum(d ** 2))
    ranging *= world.n_elements * b2 / SPEED_OF_LIGHT ** 2
    xx, yy, xy = dx * dx, dy * dy, dx * dy
    f00 = (bearing * yy + ranging * xx).sum(0)
    f11 = (bearing * xx + ranging * yy).sum(0)
    f01 = ((ranging - bearing) * xy).sum(0)
    det = f00 * f11 - f01 * f01
    tr = f00 + f11
    ok = (det > 1e-12 * tr ** 2) & (tr > 0)
    return np.where(ok, np.sqrt(np.where(ok, tr / np.where(ok, det, 1.0), 1.0)), np.inf)


def heap_temporaries(threshold_bytes: int = 1 << 28) -> bool:
    """Keep NumPy's temporaries on the heap (glibc ``mallopt``: mmap and trim thresholds raised
    to ``threshold_bytes``), so that an array of a few hundred kB is not mapped fresh, and
    page-faulted, on every operation. What glibc does by default depends on the process's
    allocation history (its mmap threshold adapts), and on this machine the same NumPy call
    over 4096 geometries took ~2.0 ms in one process and ~0.8 ms in another; the benchmarks
    call this first so that NumPy is timed at its best. Returns whether the call took effect
    (False off glibc)."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's mallopt parameters
        return bool(libc.mallopt(m_mmap_threshold, threshold_bytes)) and bool(libc.mallopt(m_trim_threshold, threshold_bytes))
    except (OSError, AttributeError):
        return False


def error_bound_gradients(world: NpWorld, stations: np.ndarray, step: float = 0.01,
                          bounds=error_bounds_closed_form) -> np.ndarray:
    """Central-difference gradients of ``bounds`` (:func:`error_bounds_closed_form`, or
    :func:`error_bounds_direct`) w.r.t. the stations.  [G, L, 2] m/m.

    All 4L perturbed geometries of all G geometries go through one vectorised call.
    """
    stations = np.asarray(stations, np.float64)
    G, L, _ = stations.shape
    eye = np.eye(2 * L).reshape(2 * L, L, 2) * step  # one coordinate perturbed per row
    pert = np.concatenate([stations[:, None] + eye, stations[:, None] - eye], axis=1)  # [G, 4L, L, 2]
    b = bounds(world, pert.reshape(G * 4 * L, L, 2)).reshape(G, 2, 2 * L)
    return ((b[:, 0] - b[:, 1]) / (2 * step)).reshape(G, L, 2)


# ---------------------------------------------------------------------------------------
# DPD: FFT DELAY TABLE + TRUST-REGION NEWTON (docs/design.md §3), batched over realisations
# ---------------------------------------------------------------------------------------
def _weighted(u: np.ndarray, waveform: np.ndarray, noise_var: np.ndarray) -> np.ndarray:
    """y_l(j) = S_j u_l(j) / sigma_l: u [..., L, J, M], noise_var [..., L] -> [..., L, J, M]."""
    s_j = np.sum(np.abs(waveform) ** 2, axis=-1)
    return u * s_j[:, None] / np.sqrt(noise_var)[..., None, None]


def _direct_cost(y: np.ndarray, stations: np.ndarray, axis: np.ndarray, p: np.ndarray, *, freqs, n_elements,
                 carrier_hz) -> np.ndarray:
    """Eq. 14 by the exact sum at one point per batch item: y [B, L, J, M], stations / axis [B, L, 2]
    (or [L, 2]), p [B, 2] -> [B] (a point on a station: r = 0, cos = 0, as dpdjax)."""
    diff = p[:, None, :] - stations
    sq = np.sum(diff * diff, -1)
    pos = sq > 0
    r = np.where(pos, np.sqrt(np.where(pos, sq, 1.0)), 0.0)
    cos_t = np.where(pos, np.sum(diff * axis, -1) / np.where(pos, r, 1.0), 0.0)
    kappa = 2 * np.pi * carrier_hz / SPEED_OF_LIGHT
    steer_conj = np.exp(-1j * kappa * cos_t[..., None] * element_offsets(n_elements, carrier_hz))  # [B, L, M]
    phase = np.exp(1j * 2 * np.pi * (r / SPEED_OF_LIGHT)[..., None] * freqs)  # [B, L, J]
    beam = np.sum(phase * np.sum(steer_conj[:, :, None, :] * y, -1), -1)  # [B, L]
    return np.sum(beam.real ** 2 + beam.imag ** 2, -1)


def _neg_log_derivatives(y: np.ndarray, stations: np.ndarray, axis: np.ndarray, p: np.ndarray, *, freqs,
                         n_elements, carrier_hz):
    """Gradient [B, 2] and Hessian [B, 2, 2] of -log C(p) in closed form (docs/design.md §3,
    ``dpdjax.estimator.neg_log_cost_derivatives``): per station the beam b = sum_jm exp(i phi) y with
    phi_jm = k_j r - q_m c, grad b = i (S_k grad r - S_q grad c),
    hess b = i (S_k hess r - S_q hess c) - (S_kk rr' - S_kq (rc' + cr') + S_qq cc')."""
    stations = np.broadcast_to(stations, y.shape[:-3] + (y.shape[-3], 2))
    axis = np.broadcast_to(axis, stations.shape)
    diff = p[:, None, :] - stations  # [B, L, 2]
    r = np.sqrt(np.sum(diff * diff, -1))
    on = r == 0
    r = np.where(on, 1.0, r)
    e = np.where(on[..., None], np.array([1.0, 0.0]), diff / r[..., None])
    c = np.sum(axis * e, -1)  # [B, L]
    q = 2 * np.pi * carrier_hz / SPEED_OF_LIGHT * element_offsets(n_elements, carrier_hz)  # [M]
    k = 2 * np.pi / SPEED_OF_LIGHT * freqs  # [J]
    sy = np.exp(-1j * c[..., None] * q)[:, :, None, :] * y  # [B, L, J, M]
    t0, tq, tqq = np.sum(sy, -1), sy @ q, sy @ (q * q)  # [B, L, J]
    ph = np.exp(1j * r[..., None] * k)  # [B, L, J]
    pk = ph * k
    s0, sk, skk = np.sum(ph * t0, -1), np.sum(pk * t0, -1), np.sum(pk * k * t0, -1)
    sq_, skq, sqq = np.sum(ph * tq, -1), np.sum(pk * tq, -1), np.sum(ph * tqq, -1)
    eye = np.eye(2)
    outer = lambda a, b: a[..., :, None] * b[..., None, :]
    ee = outer(e, e)
    ae = outer(axis, e)
    rr = r[..., None, None]
    gr, hr = e, (eye - ee) / rr
    gc = (axis - c[..., None] * e) / r[..., None]
    hc = (3 * c[..., None, None] * ee - ae - np.swapaxes(ae, -1, -2) - c[..., None, None] * eye) / rr ** 2
    gb = 1j * (sk[..., None] * gr - sq_[..., None] * gc)  # [B, L, 2]
    hb = (1j * (sk[..., None, None] * hr - sq_[..., None, None] * hc)
          - (skk[..., None, None] * outer(gr, gr) - skq[..., None, None] * (outer(gr, gc) + outer(gc, gr))
             + sqq[..., None, None] * outer(gc, gc)))
    cost = np.sum(s0.real ** 2 + s0.imag ** 2, -1)  # [B]
    grad_c = 2 * np.sum(np.real(np.conj(s0)[..., None] * gb), 1)
    hess_c = 2 * np.sum(np.real(np.conj(gb)[..., :, None] * gb[..., None, :] + np.conj(s0)[..., None, None] * hb), 1)
    cost_t = cost + np.finfo(np.float64).tiny
    g = -grad_c / cost_t[:, None]
    h = -hess_c / cost_t[:, None, None] + outer(grad_c, grad_c) / (cost_t * cost_t)[:, None, None]
    return g, h


def refine_newton(y: np.ndarray, stations: np.ndarray, axis: np.ndarray, p0: np.ndarray, *, radius: float,
                  n_iter: int, bounds: Bounds | None, freqs, n_elements, carrier_hz) -> np.ndarray:
    """Trust-region Newton on -log C from p0 [B, 2], batched (docs/design.md §3, dpdjax's ``refine``).

    Newton step where the 2x2 Hessian is positive definite, else a gradient step of the trust
    length; clipped to the radius and ``bounds``; kept only if -log C does not increase (radius
    doubled, capped at 4x), else the radius divided by 4. y [B, L, J, M]; stations / axis
    [B, L, 2] or [L, 2].
    """
    kw = dict(freqs=freqs, n_elements=n_elements, carrier_hz=carrier_hz)
    tiny = np.finfo(np.float64).tiny
    neg_log = lambda p: -np.log(_direct_cost(y, stations, axis, p, **kw) + tiny)
    p = np.array(p0, np.float64)
    fp = neg_log(p)
    rad = np.full(p.shape[0], float(radius))
    for _ in range(n_iter):
        g, h = _neg_log_derivatives(y, stations, axis, p, **kw)
        det = h[:, 0, 0] * h[:, 1, 1] - h[:, 0, 1] * h[:, 1, 0]
        pd = (h[:, 0, 0] > 0) & (det > 0)
        det_safe = np.where(pd, det, 1.0)
        newton = -np.stack([h[:, 1, 1] * g[:, 0] - h[:, 0, 1] * g[:, 1],
                            h[:, 0, 0] * g[:, 1] - h[:, 1, 0] * g[:, 0]], -1) / det_safe[:, None]
        gnorm = np.sqrt(np.sum(g * g, -1)) + tiny
        step = np.where(pd[:, None], newton, -g / gnorm[:, None] * rad[:, None])
        snorm = np.sqrt(np.sum(step * step, -1)) + tiny
        p_new = p + step * np.minimum(1.0, rad / snorm)[:, None]
        if bounds is not None:
            p_new = np.clip(p_new, [bounds[0][0], bounds[1][0]], [bounds[0][1], bounds[1][1]])
        f_new = neg_log(p_new)
        accept = f_new <= fp
        p = np.where(accept[:, None], p_new, p)
        fp = np.where(accept, f_new, fp)
        rad = np.where(accept, np.minimum(2 * rad, 4 * radius), rad / 4)
    return p


def fft_grid_cost(y: np.ndarray, sc: NpScenario, points: np.ndarray, oversample: int = 16) -> np.ndarray:
    """Eq. 14 at points [G, 2] from the FFT delay table with linear interpolation (docs/design.md §3):
    one zero-padded ifft per (station, element), N = oversample J samples over one delay period.
    y [R, L, J, M] -> [R, G]."""
    J = y.shape[-2]
    n = oversample * J
    table = n * np.fft.ifft(y, n=n, axis=-2)  # [R, L, N, M]
    df = sc.freqs[1] - sc.freqs[0] if J > 1 else 1.0
    diff = points[:, None, :] - sc.stations[None]  # [G, L, 2]
    sq = np.sum(diff * diff, -1)
    pos = sq > 0
    r = np.where(pos, np.sqrt(np.where(pos, sq, 1.0)), 0.0)
    axis = np.stack([np.cos(sc.array_angles), np.sin(sc.array_angles)], -1)
    cos_t = np.where(pos, np.sum(diff * axis, -1) / np.where(pos, r, 1.0), 0.0)
    kappa = 2 * np.pi * sc.carrier_hz / SPEED_OF_LIGHT
    steer_conj = np.exp(-1j * kappa * cos_t[..., None] * element_offsets(sc.n_elements, sc.carrier_hz))  # [G, L, M]
    x = np.mod(r / SPEED_OF_LIGHT * df * n, n)
    i0 = np.floor(x).astype(np.int64)
    frac = (x - i0)[..., None]
    i1 = np.mod(i0 + 1, n)
    i0 = np.mod(i0, n)
    lidx = np.arange(sc.stations.shape[0])[None, :]
    h = (1 - frac) * table[:, lidx, i0] + frac * table[:, lidx, i1]  # [R, G, L, M]
    beam = np.sum(steer_conj * h, -1)
    return np.sum(beam.real ** 2 + beam.imag ** 2, -1)


def estimate_fft_newton(z: np.ndarray, sc: NpScenario, *, bounds: Bounds, resolution: float = 100.0,
                        n_refine: int = 10, oversample: int = 16, chunk: int = 8) -> np.ndarray:
    """dpdjax's ``estimate`` in NumPy: eq. 12, the FFT-table eq. 14 over the same grid, the best point,
    then ``n_refine`` trust-region Newton steps (exact sum, closed-form derivatives).

    z [R, L, J, K, M] (or one realisation [L, J, K, M]) -> [R, 2] (or [2]) m. The grid search runs
    ``chunk`` realisations at a time (its [chunk, G, L, M] intermediates), the Newton steps all at once.
    """
    single = z.ndim == 4
    z = z[None] if single else z
    u = np.einsum("jk,rljkm->rljm", np.conj(sc.waveform), z) / np.sum(np.abs(sc.waveform) ** 2, 1)[:, None]
    y = _weighted(u, sc.waveform, sc.noise_var)
    pts = grid_points(bounds, resolution)
    p0 = np.concatenate([pts[np.argmax(fft_grid_cost(y[i:i + chunk], sc, pts, oversample), axis=1)]
                         for i in range(0, y.shape[0], chunk)])
    axis = np.stack([np.cos(sc.array_angles), np.sin(sc.array_angles)], -1)
    p = refine_newton(y, sc.stations, axis, p0, radius=resolution, n_iter=n_refine, bounds=bounds, freqs=sc.freqs,
                      n_elements=sc.n_elements, carrier_hz=sc.carrier_hz)
    return p[0] if single else p


# ---------------------------------------------------------------------------------------
# ONE ENVIRONMENT STEP (docs/design.md §6), batched over episodes
# ---------------------------------------------------------------------------------------
class NpEnvState(NamedTuple):
    """E episodes' states (``dpdjax.env.EnvState`` with a leading episode axis): stations [E, L, 2] m,
    estimate [E, 2] m, t [E] int, bound [E] m."""

    stations: np.ndarray
    estimate: np.ndarray
    t: np.ndarray
    bound: np.ndarray


def action_displacements(n_directions: int = 8, distances=(100.0, 300.0, 800.0)) -> np.ndarray:
    """Row 0 stays; row 1 + i + D k moves distances[k] along 2 pi i / D.  [A, 2] m."""
    ang = 2 * np.pi * np.arange(n_directions) / n_directions
    unit = np.stack([np.cos(ang), np.sin(ang)], -1)
    moves = (np.asarray(distances, np.float64)[:, None, None] * unit[None]).reshape(-1, 2)
    return np.concatenate([np.zeros((1, 2)), moves], 0)


def project(world: NpWorld, points: np.ndarray) -> np.ndarray:
    """Clip to the map, push out of the forbidden disc radially (along +x at the emitter), clip again."""
    half = world.extent / 2
    p = np.clip(points, -half, half)
    diff = p - world.emitter
    r = np.sqrt(np.sum(diff * diff, -1))
    e = np.where((r > 0)[..., None], diff / np.where(r > 0, r, 1.0)[..., None], np.array([1.0, 0.0]))
    pushed = world.emitter + (world.forbidden_radius * (1 + 1e-6)) * e
    p = np.where((r < world.forbidden_radius)[..., None], pushed, p)
    return np.clip(p, -half, half)


def sample_statistic_batched(rng: np.random.Generator, world: NpWorld, stations: np.ndarray, array_angles: np.ndarray,
                             gains: np.ndarray, noise_var: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """The statistic and noise estimate from their exact distributions (docs/design.md §2, ``sample_statistic``):

        u_l(j) ~ CN(b_l gamma_l(j), sigma_l^2 / S_j I_M),  sigma_hat_l^2 = sigma_l^2 Gamma((K-1) J M, 1) / ((K-1) J M).

    stations [E, L, 2], the fields [E, L] -> (u [E, L, J, M], sigma_hat^2 [E, L]).
    """
    J, K = world.waveform.shape
    M = world.n_elements
    diff = world.emitter - stations
    r = np.sqrt(np.sum(diff * diff, -1))
    e = np.where((r > 0)[..., None], diff / np.where(r > 0, r, 1.0)[..., None], np.array([1.0, 0.0]))
    cos_t = np.cos(array_angles) * e[..., 0] + np.sin(array_angles) * e[..., 1]
    kappa = 2 * np.pi * world.carrier_hz / SPEED_OF_LIGHT
    steer = np.exp(1j * kappa * cos_t[..., None] * element_offsets(M, world.carrier_hz))  # [E, L, M]
    delay = np.exp(-1j * 2 * np.pi * world.freqs * (r / SPEED_OF_LIGHT)[..., None])  # [E, L, J]
    mean = gains[..., None, None] * delay[..., :, None] * steer[..., None, :]
    s_j = np.sum(np.abs(world.waveform) ** 2, -1)
    scale = np.sqrt(noise_var[..., None, None] / (2 * s_j[:, None]))
    noise = scale * (rng.standard_normal(mean.shape) + 1j * rng.standard_normal(mean.shape))
    dof = max(K - 1, 1) * J * M
    return mean + noise, noise_var * rng.standard_gamma(float(dof), noise_var.shape) / dof


def agent_features(u: np.ndarray, stations: np.ndarray, array_angles: np.ndarray, noise_hat: np.ndarray, t,
                   world: NpWorld, *, t_max: int) -> np.ndarray:
    """Per-station features (``dpdjax.env.agent_features``): x/h, y/h, t/t_max, SNR estimate dB/20,
    direction-cosine estimate, cos and sin of the axis.  u [E, L, J, M] -> [E, L, 7]."""
    h = world.extent / 2
    s_j = np.sum(np.abs(world.waveform) ** 2, -1)
    K = world.waveform.shape[1]
    sig_power = np.mean(np.abs(u) ** 2 - noise_hat[..., None, None] / s_j[:, None], axis=(-2, -1))
    snr = sig_power * np.mean(s_j) / K / noise_hat
    snr_db = 10 * np.log10(np.maximum(snr, 1e-3))
    M = world.n_elements
    if M < 2:
        cos_hat = np.zeros(u.shape[:-2])
    else:
        corr = np.sum(u[..., 1:] * np.conj(u[..., :-1]), axis=(-2, -1))
        d = element_offsets(2, world.carrier_hz)
        cos_hat = np.clip(np.angle(corr) / (2 * np.pi * world.carrier_hz / SPEED_OF_LIGHT * (d[1] - d[0])), -1, 1)
    E, L = u.shape[:2]
    tt = np.broadcast_to(np.asarray(t, np.float64).reshape(-1, 1) / t_max, (E, L))
    return np.concatenate([stations / h, tt[..., None], (snr_db / 20)[..., None], cos_hat[..., None],
                           np.cos(array_angles)[..., None], np.sin(array_angles)[..., None]], -1)


def env_step_batched(world: NpWorld, state: NpEnvState, actions: np.ndarray, rng: np.random.Generator | None = None,
                     *, moves: np.ndarray, t_max: int, bound_cap: float = 1e4, track_radius: float = 200.0,
                     n_track: int = 1, statistic: Tuple[np.ndarray, np.ndarray] | None = None):
    """One step of E episodes of dpdjax's environment (default configuration), vectorised over episodes.

    Move + project, the true scenario (axes, gains, noise field), the statistic u and the noise
    estimates from their exact distribution (:func:`sample_statistic_batched`; or ``statistic``
    = (u, noise_hat) given), the features, one warm-started trust-region Newton step of the
    tracker on the stations' knowledge (their own noise estimates), the closed-form bound of the
    true geometry and the reward -log10(min(B, cap)).

    Returns (agents [E, L, 7], central [E, 7L + 2], new state, reward [E], done [E], info), like
    ``jax.vmap(LocationEnv.step)``.
    """
    stations = project(world, state.stations + moves[actions])
    angles, gains, noise_var, noise_db = _world_fields(world, stations)
    if statistic is None:
        u, noise_hat = sample_statistic_batched(rng, world, stations, angles, gains, noise_var)
    else:
        u, noise_hat = (np.asarray(x) for x in statistic)
        u = u.astype(np.complex128)
        noise_hat = noise_hat.astype(np.float64)
    h = world.extent / 2
    y = _weighted(u, world.waveform, noise_hat)
    axis = np.stack([np.cos(angles), np.sin(angles)], -1)
    new = refine_newton(y, stations, axis, state.estimate, radius=track_radius, n_iter=n_track,
                        bounds=((-h, h), (-h, h)), freqs=world.freqs, n_elements=world.n_elements,
                        carrier_hz=world.carrier_hz)
    estimate = np.where(np.all(np.isfinite(new), -1, keepdims=True), new, state.estimate)
    t = state.t + 1
    bound = error_bounds_from_fields(stations, angles, gains, noise_var, world.emitter, waveform=world.waveform,
                                     freqs=world.freqs, n_elements=world.n_elements, carrier_hz=world.carrier_hz)
    feats = agent_features(u, stations, angles, noise_hat, t, world, t_max=t_max)
    central = np.concatenate([feats.reshape(feats.shape[0], -1), estimate / h], -1)
    reward = -np.log10(np.minimum(bound, bound_cap))
    info = dict(bound=bound, estimate_error=np.linalg.norm(estimate - world.emitter, axis=-1), in_low_snr=noise_db > 3.0)
    return feats, central, NpEnvState(stations, estimate, t, bound), reward, t >= t_max, info
