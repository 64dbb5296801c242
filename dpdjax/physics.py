"""Signal model of a multi-station passive location system, and the world it lives in.

Notation follows docs/design.md sections 1-2 and the paper's eqs. 1-11 (one emitter). For stations
l = 1..L with array centroid p_l and ULA axis angle psi_l, frequency bins j and time sections k:

    z_l(j,k) = b_l a_l(p) exp(-i w_j tau_l(p)) s(j,k) + n_l(j,k)          in C^M
    n_l ~ CN(0, sigma_l^2 I_M), independent over (l, j, k)
    tau_l(p) = ||p - p_l|| / c,     w_j = 2 pi freqs[j]
    a_l(p)[m] = exp(i kappa d_m (u_l . e_l(p))),   u_l = (cos psi_l, sin psi_l)
    e_l(p) = (p - p_l) / ||p - p_l||   (unit vector from the station to the emitter)
    d_m = (m - (M-1)/2) lambda_c / 2,  kappa = 2 pi / lambda_c

Everything here is a pure function of explicit inputs, written for the smallest unit and
lifted with ``jax.vmap``. Coordinates are metres in a frame centred on the map, which keeps
float32 accurate (positions are O(1e4) m, never O(1e7)).

The world (paper section 4.1) is :class:`World`: a square map with an emitter, a forbidden
disc around it, free-space path loss, and a smooth low-SNR noise field made of anisotropic
bumps in dB; ``World.with_emitters`` / ``World.default(n_emitters)`` add further emitters, each
with its own disc and known waveform.

Several emitters (the paper's eq. 1 with H transmitters) live in :class:`MultiScenario` with an
explicit emitter axis (``emitters [H, 2]``, ``waveforms [H, J, K]``, ``gains [L, H]``) and the
``*_multi`` functions; the single-emitter API is untouched, and ``MultiScenario.from_scenario``
gives its H = 1 equivalent.
"""

from __future__ import annotations

import math
from typing import Tuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import dpdjax.maps as maps
import dpdjax.rng as rng
from dpdjax.fastmath import cis, check_trig
from dpdjax.fusion import materialized

Array = jax.Array

SPEED_OF_LIGHT = 299_792_458.0  # m/s

# ---------------------------------------------------------------------------------------
# DEFAULTS
# ---------------------------------------------------------------------------------------
# Carrier 300 MHz: lambda_c ~ 1 m. Two elements at lambda/2 (a vehicle-mounted interferometer
# direction finder). Bearing information in rad^-2 is independent of the carrier for a
# half-wavelength ULA (kappa^2 D2 = pi^2 sum (m - (M-1)/2)^2), and its position information
# falls as 1/r^2; with M = 2 it is ~1/6 of the range (TOA) information at 1 km for a broadside
# station, so the geometry matters: three coincident stations give 1.44x the bound of a balanced
# geometry on the 1 km ring in free space (more further out). M = 4 would make a station's information nearly isotropic at
# 1 km, and the geometry nearly irrelevant there.
DEFAULT_CARRIER_HZ = 300e6
DEFAULT_N_ELEMENTS = 2
# Bin spacing and count. With a known transmit time the model carries absolute delay, and
# sum_j exp(i w_j tau) is periodic in tau with period 1/df. The map's diagonal is
# 10 km * sqrt(2) = 14.14 km, so every delay difference on the map must stay below 1/df:
# df < c / 14.14 km = 21.2 kHz. df = 20 kHz gives an unambiguous range of c/df = 14.99 km,
# so the eq. 14 search over the whole map has a single delay period. J = 32 bins give a
# 640 kHz bandwidth and a range mainlobe of c/(J df) = 468 m.
DEFAULT_BIN_SPACING_HZ = 20e3
DEFAULT_N_BINS = 32
DEFAULT_N_SNAPSHOTS = 8
# SNR per element per bin (|b|^2 |s|^2 / sigma^2) at 1 km in a clear region. The coherent
# gain J*K*M = 512 (27 dB) puts the integrated SNR at ~37 dB at 1 km and ~20 dB at 7 km
# (path loss), and ~0 dB deep inside a +20 dB low-SNR region at 7 km, where DPD leaves its
# asymptotic regime, as it should.
DEFAULT_SNR_DB = 10.0
DEFAULT_REF_DISTANCE = 1000.0  # m
UNROLLED_REGIONS = 32  # World.noise_db_xy writes out the sum over up to this many low-SNR regions


def centred_freqs(n_bins: int = DEFAULT_N_BINS, spacing_hz: float = DEFAULT_BIN_SPACING_HZ) -> Array:
    """Baseband bin frequencies centred on zero: f_j = (j - (J-1)/2) df.  [J] Hz.

    Centred baseband keeps the phases w_j tau small, which is what keeps float32 accurate.
    """
    return (jnp.arange(n_bins) - (n_bins - 1) / 2.0) * spacing_hz


def unit_waveform(key: Array, n_bins: int = DEFAULT_N_BINS, n_snapshots: int = DEFAULT_N_SNAPSHOTS) -> Array:
    """A known unit-modulus random-phase waveform s(j,k) (e.g. OFDM symbols).  [J,K] complex."""
    phase = jax.random.uniform(key, (n_bins, n_snapshots), minval=-jnp.pi, maxval=jnp.pi)
    return jnp.exp(1j * phase)


# ---------------------------------------------------------------------------------------
# SAFE GEOMETRY
# ---------------------------------------------------------------------------------------
def safe_norm(v: Array, axis: int = -1, min_norm: float = 0.0) -> Array:
    """Euclidean norm whose gradient stays finite at v = 0 (double-where guard).

    Returns max(||v||, min_norm); at v = 0 the gradient is zero instead of NaN.
    """
    sq = jnp.sum(v * v, axis=axis)
    positive = sq > 0
    norm = jnp.sqrt(jnp.where(positive, sq, 1.0))
    return jnp.maximum(jnp.where(positive, norm, 0.0), min_norm)


def direction(origin: Array, target: Array) -> Tuple[Array, Array]:
    """Range and unit vector from ``origin`` [2] to ``target`` [2] (m, unitless).

    At coincident points the direction defaults to +x and the range is 0; gradients stay finite.
    """
    diff = target - origin
    r = safe_norm(diff)
    r_div = jnp.where(r > 0, r, 1.0)
    e = jnp.where(r > 0, diff / r_div, jnp.array([1.0, 0.0], dtype=diff.dtype))
    return r, e


def element_offsets(n_elements: int, carrier_hz: float) -> np.ndarray:
    """d_m = (m - (M-1)/2) lambda_c / 2: centred half-wavelength ULA element offsets.  [M] m."""
    lam = SPEED_OF_LIGHT / carrier_hz
    return (np.arange(n_elements) - (n_elements - 1) / 2.0) * lam / 2.0


def wavenumber(carrier_hz: float) -> float:
    """kappa = 2 pi / lambda_c.  rad/m."""
    return 2.0 * math.pi * carrier_hz / SPEED_OF_LIGHT


def station_response(station: Array, array_angle: Array, point: Array, freqs: Array, *,
                     n_elements: int, carrier_hz: float, trig: str = "xla") -> Array:
    """Noise-free array-and-delay response of one station to a source at ``point``.

    gamma[j, m] = a(point)[m] exp(-i w_j tau(point)), the station's block of the paper's
    Gamma(j) (eq. 8).

    Args:
      station: [2] m, array centroid p_l.
      array_angle: [] rad, ULA axis psi_l.
      point: [2] m, source position p.
      freqs: [J] Hz, baseband bin frequencies.
      trig: static, how the phase factors are computed: "xla" (``jnp.exp``; the reference) or
        "polynomial" (:func:`dpdjax.fastmath.cis`, float32, ~1e-7 absolute).
    Returns:
      [J, M] complex.
    """
    r, e = direction(station, point)
    axis = jnp.stack([jnp.cos(array_angle), jnp.sin(array_angle)])
    cos_theta = jnp.dot(axis, e)
    d = jnp.asarray(element_offsets(n_elements, carrier_hz), dtype=r.dtype)
    delay = r / SPEED_OF_LIGHT
    if check_trig(trig) == "xla":
        steer = jnp.exp(1j * wavenumber(carrier_hz) * d * cos_theta)  # [M]
        phase = jnp.exp(-1j * 2.0 * jnp.pi * freqs * delay)  # [J]
    else:
        steer = cis(wavenumber(carrier_hz) * d * cos_theta)
        phase = cis(-2.0 * jnp.pi * freqs * delay)
    return phase[:, None] * steer[None, :]


# ---------------------------------------------------------------------------------------
# SCENARIO
# ---------------------------------------------------------------------------------------
@struct.dataclass
class Scenario:
    """One geometry and everything the signal model needs (docs/design.md section 2).

    Attributes:
      stations: [L, 2] m, array centroids p_l.
      array_angles: [L] rad, each ULA's axis angle psi_l (from +x, counter-clockwise).
      emitter: [2] m, true transmitter position p.
      freqs: [J] Hz, baseband bin frequencies (w_j = 2 pi freqs[j]).
      waveform: [J, K] complex, the known s(j,k) (includes the transmit-time phase).
      gains: [L] complex, channel gains b_l (unknown to the estimator).
      noise_var: [L], per-element noise variance sigma_l^2 (same units as |b s|^2).
      carrier_hz: static float, carrier frequency (sets lambda_c and the ULA spacing).
      n_elements: static int, M.
    """

    stations: Array
    array_angles: Array
    emitter: Array
    freqs: Array
    waveform: Array
    gains: Array
    noise_var: Array
    carrier_hz: float = struct.field(pytree_node=False, default=DEFAULT_CARRIER_HZ)
    n_elements: int = struct.field(pytree_node=False, default=DEFAULT_N_ELEMENTS)

    @property
    def n_stations(self) -> int:
        return self.stations.shape[-2]

    @property
    def n_bins(self) -> int:
        return self.freqs.shape[-1]

    @property
    def n_snapshots(self) -> int:
        return self.waveform.shape[-1]

    def validate(self) -> "Scenario":
        """Check shapes and values (concrete arrays only); raise ValueError naming the field."""
        _check(self.n_elements >= 1 and int(self.n_elements) == self.n_elements,
               "n_elements", f"must be an integer >= 1, got {self.n_elements}")
        _check(np.isfinite(self.carrier_hz) and self.carrier_hz > 0,
               "carrier_hz", f"must be finite and > 0, got {self.carrier_hz}")
        st = np.asarray(self.stations)
        _check(st.ndim == 2 and st.shape[1] == 2 and st.shape[0] >= 1,
               "stations", f"must have shape [L, 2] with L >= 1, got {st.shape}")
        L = st.shape[0]
        _shape(self.array_angles, (L,), "array_angles")
        _shape(self.emitter, (2,), "emitter")
        fr = np.asarray(self.freqs)
        _check(fr.ndim == 1 and fr.shape[0] >= 1, "freqs", f"must have shape [J] with J >= 1, got {fr.shape}")
        wf = np.asarray(self.waveform)
        _check(wf.ndim == 2 and wf.shape[0] == fr.shape[0] and wf.shape[1] >= 1,
               "waveform", f"must have shape [J={fr.shape[0]}, K>=1], got {wf.shape}")
        _check(np.all(np.sum(np.abs(wf) ** 2, axis=1) > 0), "waveform",
               "every bin must carry energy (sum_k |s(j,k)|^2 > 0)")
        _shape(self.gains, (L,), "gains")
        _shape(self.noise_var, (L,), "noise_var")
        _check(np.all(np.asarray(self.noise_var) > 0), "noise_var", "must be > 0 for every station")
        for name in ("stations", "emitter", "array_angles", "freqs", "waveform", "gains", "noise_var"):
            _check(np.all(np.isfinite(np.asarray(getattr(self, name)))), name, "must be finite")
        return self


def _check(ok: bool, field: str, msg: str) -> None:
    if not bool(ok):
        raise ValueError(f"{field}: {msg}")


def _shape(x, shape, field: str) -> None:
    got = np.shape(x)
    _check(tuple(got) == tuple(shape), field, f"must have shape {list(shape)}, got {list(got)}")


def make_scenario(*, stations, emitter, array_angles=None, freqs=None, waveform=None, gains=None,
                  noise_var=None, carrier_hz: float = DEFAULT_CARRIER_HZ,
                  n_elements: int = DEFAULT_N_ELEMENTS, key=None) -> Scenario:
    """Build and validate a :class:`Scenario`, filling unspecified fields with defaults.

    Defaults: arrays broadside to the emitter, the default centred bins, a unit-modulus
    waveform from ``key`` (or key 0), unit gains and unit noise (0 dB per element per bin).
    """
    stations = jnp.asarray(stations)
    emitter = jnp.asarray(emitter)
    if stations.ndim != 2 or stations.shape[-1] != 2:
        raise ValueError(f"stations: must have shape [L, 2], got {list(stations.shape)}")
    L = stations.shape[0]
    if array_angles is None:
        array_angles = broadside_angles(stations, emitter)
    freqs = centred_freqs() if freqs is None else jnp.asarray(freqs)
    if waveform is None:
        waveform = unit_waveform(jax.random.PRNGKey(0) if key is None else key, freqs.shape[0])
    gains = jnp.ones((L,), jnp.complex64) if gains is None else jnp.asarray(gains)
    noise_var = jnp.ones((L,)) if noise_var is None else jnp.asarray(noise_var)
    sc = Scenario(stations=stations, array_angles=jnp.asarray(array_angles), emitter=emitter,
                  freqs=freqs, waveform=jnp.asarray(waveform), gains=gains, noise_var=noise_var,
                  carrier_hz=float(carrier_hz), n_elements=int(n_elements))
    return sc.validate()


def broadside_angles(stations: Array, target: Array) -> Array:
    """Array axes perpendicular to the line from each station to ``target``.  [L] rad.

    A ULA is most accurate at broadside; this is the orientation rule :class:`World` uses,
    with the map centre (the surveyed area, not the unknown emitter) as the target.
    """
    diff = target - stations
    at_target = jnp.sum(diff * diff, axis=-1) == 0
    x = jnp.where(at_target, 1.0, diff[..., 0])  # double-where: atan2(0, 0) has a NaN gradient
    y = jnp.where(at_target, 0.0, diff[..., 1])
    return jnp.arctan2(y, x) + jnp.pi / 2


def broadside_axes_xy(x: Array, y: Array) -> Tuple[Array, Array]:
    """Unit array axes (cos, sin of :func:`broadside_angles` towards the origin) of stations at
    coordinates ``x``, ``y`` (same shape S, m), without trigonometry: the axis is the direction
    to the origin, (-x, -y) / r, turned by +90 degrees, i.e. (y, -x) / r; (0, 1) at the origin
    (where :func:`broadside_angles` gives pi / 2).  -> (ax S, ay S)."""
    sq = x * x + y * y
    positive = sq > 0
    r = jnp.sqrt(jnp.where(positive, sq, 1.0))
    return jnp.where(positive, y / r, 0.0), jnp.where(positive, -x / r, 1.0)


def response(scenario: Scenario, point: Array, trig: str = "xla") -> Array:
    """Gamma for all stations at ``point``: [L, J, M] complex (eq. 8 without the gains);
    ``trig`` as in :func:`station_response`."""
    fn = lambda st, ang: station_response(st, ang, point, scenario.freqs,
                                          n_elements=scenario.n_elements,
                                          carrier_hz=scenario.carrier_hz, trig=trig)
    return jax.vmap(fn)(scenario.stations, scenario.array_angles)


def mean_signal(scenario: Scenario) -> Array:
    """Noise-free observations b_l a_l exp(-i w_j tau_l) s(j,k) (eq. 2).  [L, J, K, M] complex."""
    gam = response(scenario, scenario.emitter)  # [L, J, M]
    return scenario.gains[:, None, None, None] * gam[:, :, None, :] * scenario.waveform[None, :, :, None]


def synthesize(key: Array, scenario: Scenario) -> Array:
    """Noisy observations z_l(j,k) = mean + CN(0, sigma_l^2 I_M) (eqs. 2, 9, 10).  [L, J, K, M]."""
    mu = mean_signal(scenario)
    kr, ki = jax.random.split(key)
    real_dtype = jnp.real(mu).dtype
    scale = jnp.sqrt(scenario.noise_var / 2.0)[:, None, None, None].astype(real_dtype)
    noise = scale * (rng.normal(kr, mu.shape, real_dtype) + 1j * rng.normal(ki, mu.shape, real_dtype))
    return mu + noise


# ---------------------------------------------------------------------------------------
# WORLD
# ---------------------------------------------------------------------------------------
def bilinear(grid: Array, points: Array, half_extent: float) -> Array:
    """Bilinear interpolation of ``grid`` [ny, nx] (nodes on [-h, h]^2, row = y, column = x,
    ny, nx >= 2) at ``points`` [..., 2] m, clamped to the map.  -> [...]. Differentiable in
    ``points`` (piecewise linear) and in ``grid``."""
    return bilinear_xy(grid, points[..., 0], points[..., 1], half_extent)


def bilinear_xy(grid: Array, x: Array, y: Array, half_extent: float) -> Array:
    """:func:`bilinear` at the points with coordinates ``x``, ``y`` (same shape S, m).  -> S."""
    ny, nx = grid.shape
    h = half_extent

    def coord(v, n):  # fractional node index and the cell's lower node
        f = jnp.clip((v + h) / (2 * h) * (n - 1), 0.0, n - 1.0)
        i0 = jnp.clip(jnp.floor(f), 0, n - 2).astype(jnp.int32)
        return i0, f - i0

    i0, tx = coord(x, nx)
    j0, ty = coord(y, ny)
    g = grid.astype(x.dtype)
    return ((1 - ty) * ((1 - tx) * g[j0, i0] + tx * g[j0, i0 + 1])
            + ty * ((1 - tx) * g[j0 + 1, i0] + tx * g[j0 + 1, i0 + 1]))


# The default low-SNR regions, each a cluster of anisotropic Gaussian bumps in dB, given in
# polar form around the emitter: (range m, bearing deg, radial std m, tangential std m, peak dB).
# Three clusters cut the ring of best positions just outside the 1 km forbidden disc (at
# bearings ~25, ~150 and ~265 deg), each blocking ~50 deg of it, so an optimiser blind to them
# can put a station in one (paper Fig. 7); the gaps between them (~85, ~205, ~325 deg) admit a
# near-ideal 120-degree geometry. Two more clusters sit on the approach from the map's edge.
_DEFAULT_REGIONS_POLAR = (
    (1400.0, 25.0, 450.0, 330.0, 20.0),  # cluster A
    (1900.0, 42.0, 300.0, 250.0, 14.0),
    (1350.0, 150.0, 420.0, 300.0, 20.0),  # cluster B
    (1550.0, 128.0, 280.0, 220.0, 13.0),
    (1450.0, 265.0, 500.0, 350.0, 20.0),  # cluster C
    (1150.0, 287.0, 250.0, 200.0, 12.0),
    (4100.0, -40.0, 900.0, 450.0, 18.0),  # on the approach
    (4500.0, 132.0, 800.0, 500.0, 18.0),
)


def _polar_regions(rows):
    """(range, bearing deg, radial std, tangential std, peak) -> (cx, cy, std1, std2, angle deg, peak)."""
    out = []
    for r, b, sr, st, db in rows:
        t = math.radians(b)
        out.append((r * math.cos(t), r * math.sin(t), sr, st, b, db))
    return tuple(out)


_DEFAULT_REGIONS = _polar_regions(_DEFAULT_REGIONS_POLAR)

# Several emitters on the default map (``World.default(n_emitters)``, docs/design.md section 2):
# the paper's emitter at the centre, then (3.5 km, 0) east of it, then (-1.5 km, -3.5 km) to the
# south-west, each 3.5-4 km from the others, so one station cannot sit near two of them and the
# geometry for one emitter is poor for another. Their known waveforms correlate at 0.5 in every
# bin (eq. 12's Z_vv(j)^-1 then matters), the first keeping the single-emitter waveform.
DEFAULT_EXTRA_EMITTERS = ((3500.0, 0.0), (-1500.0, -3500.0))
DEFAULT_EMITTER_CORRELATION = maps.DEFAULT_CORRELATION  # 0.5 (a map file's default too)
MAX_DEFAULT_EMITTERS = 1 + len(DEFAULT_EXTRA_EMITTERS)


@struct.dataclass
class World:
    """The paper's map (section 4.1; docs/design.md section 6).  A pytree: vmappable over worlds.

    A square map [-extent/2, extent/2]^2 m, an isotropic emitter, a forbidden disc around it,
    free-space path loss |b| ~ lambda_c / (4 pi d), and spatially white noise whose level in
    dB is a smooth sum of anisotropic Gaussian bumps (the low-SNR regions):

        noise_var(p) = 10^(field_db(p) / 10),
        field_db(p) = sum_r peak_r exp(-1/2 (p - c_r)^T Sigma_r^-1 (p - c_r)).

    The SNR per element per bin at distance d in a clear region is
    snr_db - 20 log10(d / ref_distance).

    Attributes:
      emitter: [2] m.
      region_centres: [R, 2] m; region_scales: [R, 2] m (stds along the principal axes);
      region_angles: [R] rad (principal axis); region_db: [R] dB (peak noise rise, >= 0).
      freqs: [J] Hz; waveform: [J, K] complex (see :class:`Scenario`).
      snr_db: [] dB, SNR per element per bin at ``ref_distance`` in a clear region.
      noise_grid: None, or [ny, nx] dB: a noise rise sampled on a regular grid of nodes covering
        the map (row j at y = -h + 2h j / (ny - 1), column i at x = -h + 2h i / (nx - 1)),
        interpolated bilinearly and added to the bumps (a user's map, :meth:`from_file`).
      extra_emitters: None (one emitter, the paper's section 4), or [H-1, 2] m: further emitters
        (:meth:`with_emitters`; :attr:`emitters` lists all H, ``emitter`` first). Each has its
        own forbidden disc; the noise field is shared.
      extra_waveforms: None, or [H-1, J, K] complex: their known waveforms (:attr:`waveforms`).
      extent, forbidden_radius, ref_distance: static floats, m.
      carrier_hz: static float; n_elements: static int.

    Example:
      >>> world = World.default()
      >>> sc = world.scenario(jnp.array([[2000., 0.], [0., 2000.], [-2000., -500.]]))
      >>> sc.stations.shape
      (3, 2)
    """

    emitter: Array
    region_centres: Array
    region_scales: Array
    region_angles: Array
    region_db: Array
    freqs: Array
    waveform: Array
    snr_db: Array
    noise_grid: Array | None = None
    extra_emitters: Array | None = None
    extra_waveforms: Array | None = None
    extent: float = struct.field(pytree_node=False, default=10_000.0)
    forbidden_radius: float = struct.field(pytree_node=False, default=1_000.0)
    ref_distance: float = struct.field(pytree_node=False, default=DEFAULT_REF_DISTANCE)
    carrier_hz: float = struct.field(pytree_node=False, default=DEFAULT_CARRIER_HZ)
    n_elements: int = struct.field(pytree_node=False, default=DEFAULT_N_ELEMENTS)

    # -- construction ------------------------------------------------------------------
    @classmethod
    def create(cls, *, emitter=(0.0, 0.0), regions=_DEFAULT_REGIONS, extent: float = 10_000.0,
               forbidden_radius: float = 1_000.0, n_bins: int = DEFAULT_N_BINS,
               bin_spacing_hz: float = DEFAULT_BIN_SPACING_HZ, n_snapshots: int = DEFAULT_N_SNAPSHOTS,
               snr_db: float = DEFAULT_SNR_DB, carrier_hz: float = DEFAULT_CARRIER_HZ,
               n_elements: int = DEFAULT_N_ELEMENTS, ref_distance: float = DEFAULT_REF_DISTANCE,
               waveform_seed: int = 0) -> "World":
        """Build a validated world. ``regions`` rows: (cx, cy, std1, std2, angle_deg, peak_db)."""
        _check(np.isfinite(extent) and extent > 0, "extent", f"must be finite and > 0 m, got {extent}")
        _check(np.isfinite(forbidden_radius) and 0 <= forbidden_radius < extent / 2, "forbidden_radius",
               f"must be in [0, extent/2 = {extent / 2}) m, got {forbidden_radius}")
        _check(int(n_bins) == n_bins and n_bins >= 1, "n_bins", f"must be an integer >= 1, got {n_bins}")
        _check(int(n_snapshots) == n_snapshots and n_snapshots >= 1, "n_snapshots",
               f"must be an integer >= 1, got {n_snapshots}")
        _check(int(n_elements) == n_elements and n_elements >= 1, "n_elements",
               f"must be an integer >= 1, got {n_elements}")
        _check(np.isfinite(bin_spacing_hz) and bin_spacing_hz > 0, "bin_spacing_hz",
               f"must be finite and > 0 Hz, got {bin_spacing_hz}")
        _check(np.isfinite(carrier_hz) and carrier_hz > 0, "carrier_hz", f"must be finite and > 0 Hz, got {carrier_hz}")
        _check(np.isfinite(snr_db), "snr_db", f"must be finite, got {snr_db}")
        _check(np.isfinite(ref_distance) and ref_distance > 0, "ref_distance",
               f"must be finite and > 0 m, got {ref_distance}")
        em = np.asarray(emitter, dtype=float)
        _check(em.shape == (2,) and np.all(np.isfinite(em)), "emitter", f"must be a finite [2] position, got {em}")
        _check(np.all(np.abs(em) <= extent / 2), "emitter", f"must lie inside the map |x|,|y| <= {extent / 2} m")
        reg = np.asarray(regions, dtype=float).reshape(-1, 6)
        _check(np.all(np.isfinite(reg)), "regions", "must be finite")
        _check(np.all(reg[:, 2:4] > 0), "regions", "stds (columns 2, 3) must be > 0 m")
        _check(np.all(reg[:, 5] >= 0), "regions", "peak dB (column 5) must be >= 0")
        wf = unit_waveform(jax.random.PRNGKey(waveform_seed), int(n_bins), int(n_snapshots))
        return cls(emitter=jnp.asarray(em), region_centres=jnp.asarray(reg[:, 0:2]),
                   region_scales=jnp.asarray(reg[:, 2:4]), region_angles=jnp.asarray(np.deg2rad(reg[:, 4])),
                   region_db=jnp.asarray(reg[:, 5]), freqs=centred_freqs(int(n_bins), bin_spacing_hz),
                   waveform=wf, snr_db=jnp.asarray(float(snr_db)), extent=float(extent),
                   forbidden_radius=float(forbidden_radius), ref_distance=float(ref_distance),
                   carrier_hz=float(carrier_hz), n_elements=int(n_elements))

    @classmethod
    def default(cls, n_emitters: int = 1) -> "World":
        """The paper's environment: 10 km square, emitter at the centre, 1 km forbidden disc.

        ``n_emitters`` = 2 or 3 adds the documented further emitters
        (:data:`DEFAULT_EXTRA_EMITTERS`, waveforms correlated at
        :data:`DEFAULT_EMITTER_CORRELATION`); 1 is exactly the single-emitter world."""
        _check(isinstance(n_emitters, int) and 1 <= n_emitters <= MAX_DEFAULT_EMITTERS, "n_emitters",
               f"must be an integer in [1, {MAX_DEFAULT_EMITTERS}], got {n_emitters!r}")
        if n_emitters == 1:
            return cls.create()
        with jax.ensure_compile_time_eval():  # concrete arrays, also when called under a trace
            return cls.create().with_emitters(DEFAULT_EXTRA_EMITTERS[: n_emitters - 1])

    def with_emitters(self, extra, *, correlation: float = DEFAULT_EMITTER_CORRELATION,
                      waveform_seed: int = 1) -> "World":
        """This world with further emitters ``extra`` [H-1, 2] m (concrete), H >= 2.

        Their waveforms are drawn (key ``waveform_seed``) so that all H known waveforms have
        sample correlation ``correlation`` in every bin, the first keeping ``waveform``
        (:func:`extend_waveforms`). Every emitter must lie inside the map, and the forbidden
        discs must not touch (centres more than 2 ``forbidden_radius`` apart), so a station
        is pushed out of at most one of them. An empty ``extra`` gives the one-emitter world.
        """
        ex = np.asarray(extra, dtype=float).reshape(-1, 2)
        if ex.shape[0] == 0:
            return self.replace(extra_emitters=None, extra_waveforms=None)
        _check(np.all(np.isfinite(ex)), "extra_emitters", "must be finite")
        _check(np.all(np.abs(ex) <= self.half_extent), "extra_emitters",
               f"must lie inside the map |x|,|y| <= {self.half_extent} m, got {ex.tolist()}")
        allp = np.concatenate([np.asarray(self.emitter, float)[None], ex], 0)
        sep = np.where(np.eye(len(allp), dtype=bool), np.inf, np.linalg.norm(allp[:, None] - allp[None], axis=-1))
        _check(np.min(sep) > 2 * self.forbidden_radius, "extra_emitters",
               f"emitters must be more than 2 forbidden_radius = {2 * self.forbidden_radius} m apart, "
               f"closest pair {np.min(sep):.1f} m")
        wf = extend_waveforms(self.waveform, jax.random.PRNGKey(waveform_seed), ex.shape[0], correlation)
        return self.replace(extra_emitters=jnp.asarray(ex, dtype=jnp.asarray(self.emitter).dtype), extra_waveforms=wf)

    @classmethod
    def free_space(cls, **kwargs) -> "World":
        """The default world without low-SNR regions (pure free-space path loss)."""
        return cls.create(**kwargs).empirical()

    @classmethod
    def random(cls, key: Array, *, n_regions: int = 8, random_emitter: bool = False,
               ring_regions: int = 0, base: "World | None" = None) -> "World":
        """A random map: ``n_regions`` bumps with random centres, shapes and depths.

        Jittable and vmappable over ``key`` (shapes depend only on ``n_regions``), so a batch
        of worlds is ``jax.vmap(lambda k: World.random(k))(keys)``. Bump centres lie at a
        uniform bearing and a uniform distance in [1.2 forbidden_radius, 0.45 extent] from
        the emitter; stds 250-900 m; peaks 10-22 dB. With ``random_emitter`` the emitter is
        uniform in the central half of the map. The first ``ring_regions`` bumps are centred
        on the ring of best free-space positions instead, at a uniform distance in
        [1.1, 1.7] forbidden_radius (each then cuts that ring, as the default map's clusters
        do); their radii come from their own key (``fold_in(key, 1)``), so ``ring_regions=0``
        draws exactly the maps it drew before.
        """
        base = cls.default() if base is None else base
        _check(not (random_emitter and base.extra_emitters is not None), "random_emitter",
               "is for one emitter: a base world with several emitters keeps their positions")
        _check(isinstance(n_regions, int) and n_regions >= 1, "n_regions",
               f"must be an integer >= 1, got {n_regions!r}")
        _check(isinstance(ring_regions, int) and 0 <= ring_regions <= n_regions, "ring_regions",
               f"must be an integer in [0, n_regions = {n_regions}], got {ring_regions!r}")
        k_em, k_r, k_th, k_s, k_a, k_db = jax.random.split(key, 6)
        half = base.extent / 2
        r_min = 1.2 * base.forbidden_radius
        radius = jax.random.uniform(k_r, (n_regions,), minval=r_min, maxval=0.9 * half)
        if ring_regions:
            ring = jax.random.uniform(jax.random.fold_in(key, 1), (n_regions,), minval=1.1 * base.forbidden_radius,
                                      maxval=1.7 * base.forbidden_radius)
            radius = jnp.where(jnp.arange(n_regions) < ring_regions, ring, radius)
        theta = jax.random.uniform(k_th, (n_regions,), minval=-jnp.pi, maxval=jnp.pi)
        if random_emitter:
            emitter = jax.random.uniform(k_em, (2,), minval=-half / 2, maxval=half / 2)
        else:
            emitter = base.emitter
        centres = emitter + radius[:, None] * jnp.stack([jnp.cos(theta), jnp.sin(theta)], -1)
        return base.replace(
            emitter=emitter,
            region_centres=centres,
            region_scales=jax.random.uniform(k_s, (n_regions, 2), minval=250.0, maxval=900.0),
            region_angles=jax.random.uniform(k_a, (n_regions,), minval=0.0, maxval=jnp.pi),
            region_db=jax.random.uniform(k_db, (n_regions,), minval=10.0, maxval=22.0),
        )

    @classmethod
    def from_file(cls, path) -> "World":
        """A user's map from a JSON file of bumps or an ``.npz`` noise grid (:mod:`dpdjax.maps`
        documents both formats). A malformed file is a UsageError naming the file's field."""
        spec = maps.read_map(path)
        try:
            world = cls.create(**spec.kwargs).with_emitters(spec.extra_emitters, correlation=spec.correlation)
        except ValueError as e:
            raise maps.file_error(spec, e) from None
        return world if spec.noise_db is None else world.replace(noise_grid=jnp.asarray(spec.noise_db))

    def empirical(self) -> "World":
        """The same world without the low-SNR regions: what GA/PSO optimise on (paper Fig. 7)."""
        grid = None if self.noise_grid is None else jnp.zeros_like(self.noise_grid)
        return self.replace(region_db=jnp.zeros_like(self.region_db), noise_grid=grid)

    # -- fields ------------------------------------------------------------------------
    @property
    def half_extent(self) -> float:
        return self.extent / 2

    @property
    def n_emitters(self) -> int:
        """H, static: 1 + the number of :attr:`extra_emitters`."""
        return 1 if self.extra_emitters is None else 1 + self.extra_emitters.shape[-2]

    @property
    def emitters(self) -> Array:
        """Every emitter's position, ``emitter`` first.  [H, 2] m."""
        first = self.emitter[..., None, :]
        return first if self.extra_emitters is None else jnp.concatenate([first, self.extra_emitters], -2)

    @property
    def waveforms(self) -> Array:
        """Every emitter's known waveform, ``waveform`` first.  [H, J, K] complex."""
        first = self.waveform[..., None, :, :]
        return first if self.extra_waveforms is None else jnp.concatenate([first, self.extra_waveforms], -3)

    @property
    def wavelength(self) -> float:
        return SPEED_OF_LIGHT / self.carrier_hz

    def noise_db(self, points: Array) -> Array:
        """Noise rise over the floor, dB.  points [..., 2] m -> [...]."""
        return self.noise_db_xy(points[..., 0], points[..., 1])

    def region_quadratics(self) -> Tuple[Array, Array, Array]:
        """The exponents of the low-SNR bumps as quadratic forms: for each region r,
        -1/2 (p - c_r)^T Sigma_r^-1 (p - c_r) = a_r dx^2 + b_r dx dy + c_r dy^2 with
        (dx, dy) = p - c_r.  -> (a, b, c), each [R] 1/m^2.

        Sigma_r^-1 = R_r diag(1 / s1^2, 1 / s2^2) R_r^T, R_r the rotation by the region's angle.
        Computed once per call of :meth:`noise_db_xy`, so a point costs two subtractions, five
        products and one exponential per region, no division.
        """
        c, s = jnp.cos(self.region_angles), jnp.sin(self.region_angles)
        i1, i2 = 1.0 / self.region_scales[:, 0] ** 2, 1.0 / self.region_scales[:, 1] ** 2
        return -0.5 * (c * c * i1 + s * s * i2), -(c * s * (i1 - i2)), -0.5 * (s * s * i1 + c * c * i2)

    def noise_db_xy(self, x: Array, y: Array) -> Array:
        """:meth:`noise_db` at the points with coordinates ``x``, ``y`` (same shape S, m).  -> S dB.

        The bumps' exponents are :meth:`region_quadratics`. Up to :data:`UNROLLED_REGIONS`
        regions the sum over regions is written out, so the whole field is one elementwise
        loop over the points (XLA vectorises it over their minor axis; ``dpdjax.crlb.error_bounds``
        passes one station's geometries); more regions go through one [R, *S] intermediate.
        """
        qa, qb, qc = self.region_quadratics()
        n_regions = self.region_db.shape[0]
        if n_regions <= UNROLLED_REGIONS:
            bumps = jnp.zeros(jnp.broadcast_shapes(x.shape, y.shape), jnp.result_type(x, y))
            for r in range(n_regions):
                rx, ry = x - self.region_centres[r, 0], y - self.region_centres[r, 1]
                bumps = bumps + self.region_db[r] * jnp.exp(rx * (qa[r] * rx + qb[r] * ry) + qc[r] * (ry * ry))
        else:
            col = lambda a: a.reshape(a.shape[:1] + (1,) * x.ndim)  # [R] -> [R, 1, ..., 1]
            rx = x - col(self.region_centres[:, 0])
            ry = y - col(self.region_centres[:, 1])
            bumps = jnp.sum(col(self.region_db) * jnp.exp(rx * (col(qa) * rx + col(qb) * ry) + col(qc) * (ry * ry)),
                            axis=0)
        if self.noise_grid is None:
            return bumps
        return bumps + bilinear_xy(self.noise_grid, x, y, self.half_extent)

    def noise_var(self, points: Array) -> Array:
        """Per-element noise variance sigma^2 at ``points`` [..., 2] -> [...] (floor = 1)."""
        return 10.0 ** (self.noise_db(points) / 10.0)

    def in_low_snr(self, points: Array, threshold_db: float = 3.0) -> Array:
        """Whether ``points`` [..., 2] lie in a low-SNR region (noise rise > threshold)."""
        return self.noise_db(points) > threshold_db

    def gains(self, stations: Array) -> Array:
        """Free-space channel gains b_l = |b| exp(-i kappa d), |b| ~ lambda_c / (4 pi d).  [L] complex.

        The amplitude is normalised so the SNR per element per bin is ``snr_db`` at
        ``ref_distance``. Distances are floored at one wavelength (far field).
        """
        r = safe_norm(stations - self.emitter, min_norm=self.wavelength)
        phase = -wavenumber(self.carrier_hz) * r
        return self.gain_scale / r * jnp.exp(1j * phase)

    @property
    def gain_scale(self) -> Array:
        """|b| r: the free-space gain's amplitude times the range (m), so that the SNR per
        element per bin is ``snr_db`` at ``ref_distance`` in a clear region.  []."""
        return 10.0 ** (self.snr_db / 20.0) * self.ref_distance

    def emitter_gains(self, stations: Array) -> Array:
        """Free-space gains b_lh of every station [L, 2] for every emitter, as :meth:`gains`.  [L, H] complex."""
        r = safe_norm(stations[:, None, :] - self.emitters[None], min_norm=self.wavelength)  # [L, H]
        return self.gain_scale / r * jnp.exp(1j * (-wavenumber(self.carrier_hz) * r))

    def snr_db_at(self, points: Array) -> Array:
        """SNR per element per bin at ``points`` [..., 2], dB (for plots and observations)."""
        r = safe_norm(points - self.emitter, min_norm=self.wavelength)
        return self.snr_db - 20.0 * jnp.log10(r / self.ref_distance) - self.noise_db(points)

    def array_angles(self, stations: Array) -> Array:
        """Array orientation rule: each ULA broadside to the map centre.  [L] rad."""
        return broadside_angles(stations, jnp.zeros(2, stations.dtype))

    def scenario(self, stations: Array, array_angles: Array | None = None) -> Scenario:
        """The :class:`Scenario` for stations [L, 2] m in this world. Differentiable in ``stations``."""
        angles = self.array_angles(stations) if array_angles is None else array_angles
        return Scenario(stations=stations, array_angles=angles, emitter=self.emitter, freqs=self.freqs,
                        waveform=self.waveform, gains=self.gains(stations),
                        noise_var=self.noise_var(stations), carrier_hz=self.carrier_hz,
                        n_elements=self.n_elements)

    def multi_scenario(self, stations: Array, array_angles: Array | None = None) -> "MultiScenario":
        """The :class:`MultiScenario` of every emitter for stations [L, 2] m in this world (H >= 1;
        for H = 1 the lift of :meth:`scenario`). Differentiable in ``stations``."""
        angles = self.array_angles(stations) if array_angles is None else array_angles
        return MultiScenario(stations=stations, array_angles=angles, emitters=self.emitters, freqs=self.freqs,
                             waveforms=self.waveforms, gains=self.emitter_gains(stations),
                             noise_var=self.noise_var(stations), carrier_hz=self.carrier_hz,
                             n_elements=self.n_elements)

    def feasible(self, points: Array) -> Array:
        """Inside the map and outside every emitter's forbidden disc.  [..., 2] -> [...] bool."""
        inside = jnp.all(jnp.abs(points) <= self.half_extent, axis=-1)
        outside_disc = jnp.sum((points - self.emitter) ** 2, axis=-1) >= self.forbidden_radius ** 2
        if self.extra_emitters is not None:
            d2 = jnp.sum((points[..., None, :] - self.extra_emitters) ** 2, axis=-1)
            outside_disc = outside_disc & jnp.all(d2 >= self.forbidden_radius ** 2, axis=-1)
        return inside & outside_disc

    def project(self, points: Array, margin: float = 0.0) -> Array:
        """Nearest feasible point: clip to the map, then push out of the forbidden disc (of each
        emitter in turn: the discs do not touch, so a point is in at most one).

        points [..., 2] m -> [..., 2] m. A point at the emitter itself is pushed along +x.
        ``margin`` keeps points that far inside the feasible set.
        """
        half = self.half_extent - margin
        p = jnp.clip(points, -half, half)
        r_min = self.forbidden_radius + margin
        centres = [self.emitter] + ([] if self.extra_emitters is None else list(self.extra_emitters))
        for centre in centres:
            r, e = jax.vmap(direction, in_axes=(None, 0))(centre, p.reshape(-1, 2))
            r = r.reshape(p.shape[:-1])
            e = e.reshape(p.shape)
            pushed = centre + (r_min * (1 + 1e-6)) * e  # just outside, despite rounding
            p = jnp.where((r < r_min)[..., None], pushed, p)
        return jnp.clip(p, -self.half_extent, self.half_extent)


def sample_statistic(key: Array, scenario: Scenario, trig: str = "xla", materialize: bool = False
                     ) -> Tuple[Array, Array]:
    """Draw the DPD statistic and the noise estimate directly from their exact distributions.

    Equivalent in distribution to ``dpdjax.estimator.dpd_statistic(synthesize(key, sc), sc)``
    and ``dpdjax.estimator.noise_estimate(...)``, at O(LJM) instead of O(LJKM) random numbers:

        u_l(j) ~ CN(b_l gamma_l(j), sigma_l^2 / S_j I_M),
        sigma_hat_l^2 = R_l / ((K-1) J M),  R_l ~ sigma_l^2 Gamma((K-1) J M, 1),

    where R_l = sum_jkm |z - s u|^2 is the least-squares residual, independent of u.

    The normal draws come from :func:`dpdjax.rng.normal` (the same numbers as
    ``jax.random.normal``, cheaper on CPU); ``trig`` is :func:`station_response`'s.
    ``materialize`` (static): store the mean and the two normal draws before they are
    combined (:func:`dpdjax.fusion.materialized`): the same draws and the same statistic to the
    last bit, but on CPU XLA otherwise merges hash, erfinv and phase factors into one slow
    loop (4x slower here).

    Returns:
      (u [L, J, M] complex, sigma_hat^2 [L]). Needs K >= 2 for the noise estimate.
    """
    L, J, K, M = scenario.n_stations, scenario.n_bins, scenario.n_snapshots, scenario.n_elements
    k_u, k_r = jax.random.split(key)
    store = materialized if materialize else (lambda fn: fn())
    mean = store(lambda: scenario.gains[:, None, None] * response(scenario, scenario.emitter, trig))  # [L, J, M]
    real_dtype = jnp.real(mean).dtype
    s_j = jnp.sum(jnp.abs(scenario.waveform) ** 2, axis=-1).astype(real_dtype)
    scale = jnp.sqrt(scenario.noise_var[:, None, None] / (2 * s_j[None, :, None]))
    ku1, ku2 = jax.random.split(k_u)
    n_re, n_im = store(lambda: (rng.normal(ku1, mean.shape, real_dtype), rng.normal(ku2, mean.shape, real_dtype)))
    noise = scale * (n_re + 1j * n_im)
    dof = max(K - 1, 1) * J * M
    resid = scenario.noise_var * jax.random.gamma(k_r, float(dof), (L,), real_dtype)
    return mean + noise, resid / dof


# ---------------------------------------------------------------------------------------
# SEVERAL EMITTERS (the paper's H-transmitter model, eqs. 1, 5-8, 12)
# ---------------------------------------------------------------------------------------
# The single-emitter API above is left exactly as it is. H emitters live in their own pytree,
# MultiScenario, with an explicit leading emitter axis; MultiScenario.from_scenario lifts a
# Scenario to H = 1 and the *_multi functions then reproduce the single-emitter results (to
# rounding; tested to 1e-12 in float64, with the same random draws). docs/design.md section 2.
#
# Notation. v(j,k) = [s_1(j,k), ..., s_H(j,k)]^T in C^H (the paper's v_bar, eq. 5). The
# waveform Gram matrix of bin j is
#     Q_j[h, h'] = sum_k conj(s_h(j,k)) s_h'(j,k)          (Hermitian, [H, H]),
# so the paper's Z_vv(j) = (1/K) sum_k v v^H = conj(Q_j) / K = Q_j^T / K, and Q_j[h, h] = S_hj.


@struct.dataclass
class MultiScenario:
    """H emitters with known waveforms, seen by L stations through one noise field.

        z_l(j,k) = sum_h b_lh gamma_l(p_h)(j) s_h(j,k) + n_l(j,k),   n_l ~ CN(0, sigma_l^2 I_M)

    (the paper's eq. 1 after the DFT of eqs. 2-4; docs/design.md section 2).

    Attributes:
      stations: [L, 2] m; array_angles: [L] rad (as in :class:`Scenario`).
      emitters: [H, 2] m, true transmitter positions p_h.
      freqs: [J] Hz.
      waveforms: [H, J, K] complex, the known s_h(j,k) (correlated across h or not).
      gains: [L, H] complex, channel gains b_lh (unknown to the estimator).
      noise_var: [L], per-element noise variance sigma_l^2 (common to all emitters).
      carrier_hz: static float; n_elements: static int, M.

    Example:
      >>> ms = MultiScenario.from_scenario(make_scenario(stations=jnp.array([[2e3, 0.], [0., 2e3]]),
      ...                                                emitter=jnp.zeros(2)))
      >>> ms.emitters.shape, ms.waveforms.shape, ms.gains.shape
      ((1, 2), (1, 32, 8), (2, 1))
    """

    stations: Array
    array_angles: Array
    emitters: Array
    freqs: Array
    waveforms: Array
    gains: Array
    noise_var: Array
    carrier_hz: float = struct.field(pytree_node=False, default=DEFAULT_CARRIER_HZ)
    n_elements: int = struct.field(pytree_node=False, default=DEFAULT_N_ELEMENTS)

    @property
    def n_emitters(self) -> int:
        return self.emitters.shape[-2]

    @property
    def n_stations(self) -> int:
        return self.stations.shape[-2]

    @property
    def n_bins(self) -> int:
        return self.freqs.shape[-1]

    @property
    def n_snapshots(self) -> int:
        return self.waveforms.shape[-1]

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> "MultiScenario":
        """The H = 1 multi-emitter view of a single-emitter :class:`Scenario` (no copies of data)."""
        return cls(stations=scenario.stations, array_angles=scenario.array_angles,
                   emitters=scenario.emitter[None, :], freqs=scenario.freqs,
                   waveforms=scenario.waveform[None], gains=scenario.gains[:, None],
                   noise_var=scenario.noise_var, carrier_hz=scenario.carrier_hz,
                   n_elements=scenario.n_elements)

    def emitter_scenario(self, h: int) -> Scenario:
        """Emitter ``h`` (static int) alone: a :class:`Scenario` with its position, waveform, gains."""
        return Scenario(stations=self.stations, array_angles=self.array_angles, emitter=self.emitters[h],
                        freqs=self.freqs, waveform=self.waveforms[h], gains=self.gains[:, h],
                        noise_var=self.noise_var, carrier_hz=self.carrier_hz, n_elements=self.n_elements)

    def validate(self) -> "MultiScenario":
        """Check shapes and values (concrete arrays only); raise ValueError naming the field.

        Does not require Z_vv(j) to be invertible (the Fisher information exists without it,
        e.g. for waveforms on disjoint bins); :func:`waveforms_separable` checks that.
        """
        _check(self.n_elements >= 1 and int(self.n_elements) == self.n_elements,
               "n_elements", f"must be an integer >= 1, got {self.n_elements}")
        _check(np.isfinite(self.carrier_hz) and self.carrier_hz > 0,
               "carrier_hz", f"must be finite and > 0, got {self.carrier_hz}")
        st = np.asarray(self.stations)
        _check(st.ndim == 2 and st.shape[1] == 2 and st.shape[0] >= 1,
               "stations", f"must have shape [L, 2] with L >= 1, got {st.shape}")
        L = st.shape[0]
        em = np.asarray(self.emitters)
        _check(em.ndim == 2 and em.shape[1] == 2 and em.shape[0] >= 1,
               "emitters", f"must have shape [H, 2] with H >= 1, got {em.shape}")
        H = em.shape[0]
        _shape(self.array_angles, (L,), "array_angles")
        fr = np.asarray(self.freqs)
        _check(fr.ndim == 1 and fr.shape[0] >= 1, "freqs", f"must have shape [J] with J >= 1, got {fr.shape}")
        wf = np.asarray(self.waveforms)
        _check(wf.ndim == 3 and wf.shape[0] == H and wf.shape[1] == fr.shape[0] and wf.shape[2] >= 1,
               "waveforms", f"must have shape [H={H}, J={fr.shape[0]}, K>=1], got {wf.shape}")
        _check(np.all(np.sum(np.abs(wf) ** 2, axis=(1, 2)) > 0), "waveforms",
               "every emitter must carry energy (sum_jk |s_h(j,k)|^2 > 0)")
        _shape(self.gains, (L, H), "gains")
        _shape(self.noise_var, (L,), "noise_var")
        _check(np.all(np.asarray(self.noise_var) > 0), "noise_var", "must be > 0 for every station")
        for name in ("stations", "emitters", "array_angles", "freqs", "waveforms", "gains", "noise_var"):
            _check(np.all(np.isfinite(np.asarray(getattr(self, name)))), name, "must be finite")
        return self


def make_multi_scenario(*, stations, emitters, array_angles=None, freqs=None, waveforms=None, gains=None,
                        noise_var=None, carrier_hz: float = DEFAULT_CARRIER_HZ,
                        n_elements: int = DEFAULT_N_ELEMENTS, key=None) -> MultiScenario:
    """Build and validate a :class:`MultiScenario`, filling unspecified fields with defaults.

    Defaults: arrays broadside to the emitters' centroid, the default centred bins, H
    independent unit-modulus waveforms from ``key`` (or key 0; see :func:`correlated_waveforms`
    for a prescribed correlation), unit gains [L, H] and unit noise.
    """
    stations = jnp.asarray(stations)
    emitters = jnp.asarray(emitters)
    if stations.ndim != 2 or stations.shape[-1] != 2:
        raise ValueError(f"stations: must have shape [L, 2], got {list(stations.shape)}")
    if emitters.ndim != 2 or emitters.shape[-1] != 2:
        raise ValueError(f"emitters: must have shape [H, 2], got {list(emitters.shape)}")
    L, H = stations.shape[0], emitters.shape[0]
    if array_angles is None:
        array_angles = broadside_angles(stations, jnp.mean(emitters, axis=0))
    freqs = centred_freqs() if freqs is None else jnp.asarray(freqs)
    if waveforms is None:
        keys = jax.random.split(jax.random.PRNGKey(0) if key is None else key, H)
        waveforms = jax.vmap(lambda k: unit_waveform(k, freqs.shape[0]))(keys)
    gains = jnp.ones((L, H), jnp.complex64) if gains is None else jnp.asarray(gains)
    noise_var = jnp.ones((L,)) if noise_var is None else jnp.asarray(noise_var)
    ms = MultiScenario(stations=stations, array_angles=jnp.asarray(array_angles), emitters=emitters,
                       freqs=freqs, waveforms=jnp.asarray(waveforms), gains=gains, noise_var=noise_var,
                       carrier_hz=float(carrier_hz), n_elements=int(n_elements))
    return ms.validate()


def correlated_waveforms(key: Array, n_emitters: int, correlation: float = 0.0,
                         n_bins: int = DEFAULT_N_BINS, n_snapshots: int = DEFAULT_N_SNAPSHOTS) -> Array:
    """H waveforms whose sample correlation in every bin is exactly ``correlation``.  [H, J, K] complex.

    Per bin j: Q_j = sum_k conj(v) v^T = K C with C = (1 - rho) I + rho 1 1^T (unit diagonal,
    every off-diagonal rho; needs -1/(H-1) < rho < 1 and K >= H). Built as sqrt(K) Y R with Y
    [K, H] the orthonormalised columns of a complex Gaussian draw and R the upper Cholesky factor
    of C (C = R^H R). ``correlation = 0`` gives codes orthogonal over k in every bin. Energy per
    bin S_hj = K (as for :func:`unit_waveform`), but not unit modulus.
    """
    H, J, K = int(n_emitters), int(n_bins), int(n_snapshots)
    if not K >= H:
        raise ValueError(f"n_snapshots: need K >= H = {H} for linearly independent waveforms, got {K}")
    rho = float(correlation)
    if not (H == 1 or -1.0 / (H - 1) < rho < 1.0):
        raise ValueError(f"correlation: must lie in (-1/(H-1), 1) for H = {H}, got {rho}")
    kr, ki = jax.random.split(key)
    g = jax.random.normal(kr, (J, K, H)) + 1j * jax.random.normal(ki, (J, K, H))
    y, _ = jnp.linalg.qr(g)  # [J, K, H], y^H y = I
    c = (1.0 - rho) * np.eye(H) + rho * np.ones((H, H))
    r = np.linalg.cholesky(c).T  # upper, c = r^T r (real)
    v = math.sqrt(K) * y @ jnp.asarray(r, dtype=y.dtype)  # [J, K, H]
    return jnp.transpose(v, (2, 0, 1))


def extend_waveforms(waveform: Array, key: Array, n_extra: int, correlation: float = 0.0) -> Array:
    """Waveforms for ``n_extra`` further emitters beside a given one.  [H-1, J, K] complex.

    With s_1 = ``waveform`` [J, K] of energy K in every bin (:func:`unit_waveform`), the H = 1 +
    n_extra waveforms (s_1 and the returned ones) have sample correlation exactly ``correlation`` between
    every pair in every bin, as :func:`correlated_waveforms`: per bin, Y = [s_1 / ||s_1||, Y']
    with Y' [K, H-1] orthonormal and orthogonal to s_1 (a complex Gaussian draw from ``key``,
    projected and orthonormalised), and (s_1, s_2, ..) = sqrt(K) Y R, R the upper Cholesky factor
    of C = (1 - rho) I + rho 1 1^T, whose first column is e_1 (so s_1 is kept). Needs K >= H.
    """
    H, (J, K) = 1 + int(n_extra), waveform.shape
    if not K >= H:
        raise ValueError(f"n_snapshots: need K >= H = {H} for linearly independent waveforms, got {K}")
    rho = float(correlation)
    if not -1.0 / (H - 1) < rho < 1.0:
        raise ValueError(f"correlation: must lie in (-1/(H-1), 1) for H = {H}, got {rho}")
    y0 = waveform / jnp.linalg.norm(waveform, axis=-1, keepdims=True)  # [J, K]
    kr, ki = jax.random.split(key)
    g = (jax.random.normal(kr, (J, K, H - 1)) + 1j * jax.random.normal(ki, (J, K, H - 1))).astype(waveform.dtype)
    g = g - y0[:, :, None] * jnp.einsum("jk,jkh->jh", jnp.conj(y0), g)[:, None, :]
    y_rest, _ = jnp.linalg.qr(g)  # [J, K, H-1], orthonormal and orthogonal to y0 (to rounding)
    y = jnp.concatenate([y0[:, :, None], y_rest], -1)  # [J, K, H]
    c = (1.0 - rho) * np.eye(H) + rho * np.ones((H, H))
    r = np.linalg.cholesky(c).T
    v = math.sqrt(K) * y @ jnp.asarray(r[:, 1:], dtype=y.dtype)  # [J, K, H-1]
    return jnp.transpose(v, (2, 0, 1))


def waveform_gram(waveforms: Array) -> Array:
    """Q_j[h, h'] = sum_k conj(s_h(j,k)) s_h'(j,k): the waveforms' Gram matrix per bin.  [J, H, H].

    The paper's Z_vv(j) (eq. 12) is conj(Q_j) / K. For H = 1 it is S_j.
    """
    return jnp.einsum("hjk,gjk->jhg", jnp.conj(waveforms), waveforms)


def effective_energy(waveforms: Array) -> Array:
    """E_hj = 1 / [Q_j^-1]_hh: the inverse noise variance of the eq. 12 estimate u_h(j) per unit sigma^2.  [H, J].

    The energy of s_h(j, .) orthogonal to the other emitters' waveforms: S_j for H = 1,
    S_hj (1 - rho^2) for two waveforms of equal energy with correlation rho.
    """
    q = waveform_gram(waveforms)
    diag = jnp.real(jnp.diagonal(jnp.linalg.inv(q), axis1=-2, axis2=-1))  # [J, H]
    return jnp.transpose(1.0 / diag)


def waveforms_separable(waveforms: Array, rtol: float = 1e-6) -> bool:
    """Whether every Z_vv(j) is invertible (concrete arrays): needed by eq. 12 for H >= 2."""
    q = np.asarray(waveform_gram(waveforms))
    ev = np.linalg.eigvalsh(q)  # [J, H], ascending
    return bool(np.all(ev[:, 0] > rtol * np.maximum(ev[:, -1], np.finfo(float).tiny)))


def multi_response(ms: MultiScenario) -> Array:
    """gamma_l(p_h)(j, m) for every emitter and station: [H, L, J, M] complex (eq. 8's Gamma_h)."""
    fn = lambda p: response(ms, p)  # reads only the array and bin fields
    return jax.vmap(fn)(ms.emitters)


def multi_statistic_mean(ms: MultiScenario) -> Array:
    """A_h(l, j) = b_lh gamma_l(p_h)(j): the noise-free eq. 12 statistic.  [H, L, J, M] complex."""
    return jnp.transpose(ms.gains)[:, :, None, None] * multi_response(ms)


def mean_signal_multi(ms: MultiScenario) -> Array:
    """Noise-free sum_h b_lh gamma_l(p_h)(j) s_h(j,k) (eq. 1 in bins, eqs. 5-8).  [L, J, K, M] complex."""
    a = multi_statistic_mean(ms)  # [H, L, J, M]
    return jnp.einsum("hljm,hjk->ljkm", a, ms.waveforms)


def synthesize_multi(key: Array, ms: MultiScenario) -> Array:
    """Noisy observations: :func:`mean_signal_multi` + CN(0, sigma_l^2 I_M).  [L, J, K, M].

    Draws the noise exactly as :func:`synthesize` does (same key use, same numbers).
    """
    mu = mean_signal_multi(ms)
    kr, ki = jax.random.split(key)
    real_dtype = jnp.real(mu).dtype
    scale = jnp.sqrt(ms.noise_var / 2.0)[:, None, None, None].astype(real_dtype)
    noise = scale * (rng.normal(kr, mu.shape, real_dtype) + 1j * rng.normal(ki, mu.shape, real_dtype))
    return mu + noise


def statistic_noise_factor(waveforms: Array) -> Array:
    """Lower Cholesky factor C_j of Q_j^-1 (Q_j = :func:`waveform_gram`).  [J, H, H].

    The eq. 12 noise N(j)[:, l, m] in C^H is CN(0, sigma_l^2 Q_j^-1) = sigma_l C_j CN(0, I_H).
    For H = 1, C_j = 1 / sqrt(S_j).
    """
    q = waveform_gram(waveforms)
    return jnp.linalg.cholesky(jnp.linalg.inv(q))


def sample_statistic_multi(key: Array, ms: MultiScenario) -> Tuple[Array, Array]:
    """Draw the eq. 12 statistic U and the noise estimate from their exact joint distribution.

    Equivalent in distribution to ``dpdjax.estimator.dpd_statistic_multi(synthesize_multi(key, ms), ms)``
    and ``noise_estimate_multi(...)``, at O(HLJM) random numbers (docs/design.md section 2):

        U_h(l, j) = b_lh gamma_l(p_h)(j) + N_h(l, j),
        (N_1, ..., N_H)(l, j, m) ~ CN(0, sigma_l^2 Q_j^-1),  independent over (l, j, m),
        sigma_hat_l^2 = R_l / ((K-H) J M),  R_l ~ sigma_l^2 Gamma((K-H) J M, 1),  R independent of U.

    Q_j^-1 = (K Z_vv(j))^-1 conjugated: each row of the paper's U(j) = Z_zv Z_vv^-1 (a row vector
    over h) has E[N_row^H N_row] = sigma^2 Z_vv(j)^-1 / K. For H = 1 this is exactly
    :func:`sample_statistic` (same key use, same draws, equal to rounding).

    Returns:
      (U [H, L, J, M] complex, sigma_hat^2 [L]). Needs every Z_vv(j) invertible (K >= H) and,
      for the noise estimate, K > H.
    """
    H = ms.n_emitters
    L, J, K, M = ms.n_stations, ms.n_bins, ms.n_snapshots, ms.n_elements
    k_u, k_r = jax.random.split(key)
    mean = multi_statistic_mean(ms)  # [H, L, J, M]
    real_dtype = jnp.real(mean).dtype
    chol = statistic_noise_factor(ms.waveforms).astype(mean.dtype)  # [J, H, H]
    ku1, ku2 = jax.random.split(k_u)
    white = (rng.normal(ku1, mean.shape, real_dtype) + 1j * rng.normal(ku2, mean.shape, real_dtype))
    scale = jnp.sqrt(ms.noise_var / 2.0).astype(real_dtype)[None, :, None, None]
    noise = scale * jnp.einsum("jhg,gljm->hljm", chol, white)
    dof = max(K - H, 1) * J * M
    resid = ms.noise_var * jax.random.gamma(k_r, float(dof), (L,), real_dtype)
    return mean + noise, resid / dof
