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
                   n_elements=int(world.n_elements))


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
