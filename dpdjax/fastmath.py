"""exp(i x) for float32 phases by a vectorisable polynomial (the environment's fast path).

XLA's CPU backend computes ``jnp.sin`` / ``jnp.cos`` element by element through scalar library
calls (~6 ns each on the development VM), and the environment evaluates a few hundred phase
factors exp(i w_j tau) a_m per episode-step. :func:`cis` computes both from one Cody-Waite
range reduction by pi/4 (three-part constant) and the minimax polynomials of the Cephes
single-precision ``sinf`` / ``cosf`` on [-pi/4, pi/4], all element-wise arithmetic that XLA
fuses and vectorises (~2 ns for the pair; ``benchmarks/breakdown.py``).

Accuracy: absolute error <= 1e-7 for |x| <= 8192 rad (8.8e-8 measured) (``tests/test_fastmath.py`` against
float64), against ~6e-8 for ``jnp.exp(1j * x)``. Beyond 8192 rad the three-part reduction
loses digits; the environment's phases stay below ~100 rad (delays over the map times the band)
and ~5 rad (steering), while the carrier phase of the gains (~1e5 rad) keeps ``jnp.exp``.
Non-float32 inputs go to ``jnp.exp(1j * x)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

CIS_MAX_ABS = 8192.0  # rad; the range over which cis meets its stated accuracy

_FOUR_OVER_PI = np.float32(4.0 / np.pi)
_DP1, _DP2, _DP3 = np.float32(0.78515625), np.float32(2.4187564849853515625e-4), np.float32(3.77489497744594108e-8)
_SIN = (np.float32(-1.9515295891e-4), np.float32(8.3321608736e-3), np.float32(-1.6666654611e-1))
_COS = (np.float32(2.443315711809948e-5), np.float32(-1.388731625493765e-3), np.float32(4.166664568298827e-2))


def sincos(x: Array):
    """(sin x, cos x) of a float32 array (same shape), by range reduction and polynomials."""
    ax = jnp.abs(x)
    j = (ax * _FOUR_OVER_PI).astype(jnp.int32)
    j = (j + 1) & ~1  # even octant index: |x| = j pi/4 + z, |z| <= pi/4
    y = j.astype(x.dtype)
    z = ((ax - y * _DP1) - y * _DP2) - y * _DP3
    zz = z * z
    cos_z = ((_COS[0] * zz + _COS[1]) * zz + _COS[2]) * zz * zz - np.float32(0.5) * zz + np.float32(1.0)
    sin_z = ((_SIN[0] * zz + _SIN[1]) * zz + _SIN[2]) * zz * z + z
    q = j & 7  # 0, 2, 4 or 6: |x| is near 0, pi/2, pi or 3 pi/2 (mod 2 pi)
    swap = (q == 2) | (q == 6)
    s = jnp.where(swap, cos_z, sin_z)
    c = jnp.where(swap, sin_z, cos_z)
    s = jnp.where(q >= 4, -s, s)
    c = jnp.where((q == 2) | (q == 4), -c, c)
    return jnp.where(x < 0, -s, s), c


def cis(x: Array) -> Array:
    """exp(i x) for real x: complex64 from :func:`sincos` for float32, ``jnp.exp(1j * x)`` otherwise."""
    if x.dtype != jnp.float32:
        return jnp.exp(1j * x)
    s, c = sincos(x)
    return jax.lax.complex(c, s)


TRIG_MODES = ("xla", "polynomial")


def check_trig(trig: str) -> str:
    """``trig`` if it names a mode of the phase factors ("xla": ``jnp.exp``, the reference;
    "polynomial": :func:`cis`), else a ValueError naming the field."""
    if trig not in TRIG_MODES:
        raise ValueError(f"trig: must be one of {TRIG_MODES}, got {trig!r}")
    return trig


def phase_factor(x: Array, trig: str) -> Array:
    """exp(i x) by ``trig``'s method (see :func:`check_trig`)."""
    return jnp.exp(1j * x) if check_trig(trig) == "xla" else cis(x)
