"""Random numbers for the hot paths: JAX's own Threefry draws, bit for bit, at a fraction of the cost on CPU.

``jax.random.bits`` with the default Threefry-2x32 key and ``jax_threefry_partitionable`` (the
default) computes, for the row-major flat index n of each output element,

    (x0, x1) = Threefry-2x32-20(key, (hi32(n), lo32(n))),   bits[n] = x0 ^ x1

(Salmon et al., SC 2011: five groups of four rounds, a key injection after each group). On the
CPU backend JAX lowers the 20 rounds as a rolled loop of five iterations (to keep compile time
down), and XLA then cannot fuse the hash into one vectorised loop over the outputs: at the
environment's sizes (768 words per episode-step, 1024 episodes) that lowering takes ~4 us per
episode-step against ~0.6 us for the same rounds written out here, which XLA fuses
(``benchmarks/breakdown.py`` measures both).

:func:`bits`, :func:`uniform` and :func:`normal` compute exactly what ``jax.random.bits``,
``jax.random.uniform`` and ``jax.random.normal`` compute (same key, same shape, same float32
output bits; tested in ``tests/test_fast_kernels.py``; like JAX's they are jitted functions,
so XLA compiles the float arithmetic alike whether they are called eagerly or inlined), so
switching a call site changes no result. Keys of another implementation, the non-partitionable
Threefry mode, more than 2^32 outputs and non-float32 outputs are handed to ``jax.random``
itself.

Every other ``jax.random`` call (key splits, the actors' categorical sampling, the noise
estimate's gamma draws, permutations) goes through JAX's Threefry primitive.
:func:`set_threefry_lowering` makes JAX lower that primitive on CPU as it does on the other
backends, its rounds written out (``import dpdjax`` does so when ``DPDJAX_UNROLLED_THREEFRY=1``):
the same random bits, with the rolled loops' per-iteration work gone from every program
compiled afterwards; ``jax.random.normal`` itself then runs about as fast as :func:`normal`.
Float arithmetic that reads the bits may be compiled into other fusions and round differently
in the last bit, so a training's parameters change. For ``general``'s whole update it gained
too little to be the default (``python -m benchmarks.update_variants --compare threefry``;
``benchmarks/README.md``).
"""

from __future__ import annotations

import functools
import math
import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax._src.interpreters import mlir as _mlir  # private: the pinned JAX's lowering registry
from jax._src.random import threefry2x32 as _threefry

Array = jax.Array

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)
UNROLLED_ENV = "DPDJAX_UNROLLED_THREEFRY"  # "1": ``import dpdjax`` lowers JAX's Threefry unrolled on CPU
_lowering = {"unrolled": False}  # what set_threefry_lowering last registered


def _key_words(key: Array):
    """(k0, k1) uint32 of a Threefry key (raw uint32[2] or typed), or None for another kind of key."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if jax.random.key_impl(key) != "threefry2x32":
            return None
        key = jax.random.key_data(key)
    if key.shape != (2,) or key.dtype != jnp.uint32:
        return None
    return key[0], key[1]


def _rotl(x: Array, r: int) -> Array:
    return lax.shift_left(x, np.uint32(r)) | lax.shift_right_logical(x, np.uint32(32 - r))


def threefry2x32(k0: Array, k1: Array, x0: Array, x1: Array):
    """Threefry-2x32 with 20 rounds on counter words (x0, x1) under key (k0, k1), unrolled.

    The same hash as JAX's ``threefry2x32_p`` (rotation constants, key schedule and the
    injection counter of Random123), element-wise over broadcast uint32 arrays."""
    ks = (k0, k1, k0 ^ k1 ^ _PARITY)
    x0 = x0 + ks[0]
    x1 = x1 + ks[1]
    for group in range(5):
        for r in _ROTATIONS[group % 2]:
            x0 = x0 + x1
            x1 = _rotl(x1, r) ^ x0
        x0 = x0 + ks[(group + 1) % 3]
        x1 = x1 + ks[(group + 2) % 3] + np.uint32(group + 1)
    return x0, x1


def _fast_path(key: Array, shape: Sequence[int]):
    words = _key_words(key)
    if words is None or not jax.config.jax_threefry_partitionable or math.prod(shape) >= 2 ** 32:
        return None
    return words


@functools.partial(jax.jit, static_argnames=("shape",))
def bits(key: Array, shape: Sequence[int] = ()) -> Array:
    """uint32 random bits of ``shape``: equal to ``jax.random.bits(key, shape)``."""
    shape = tuple(int(d) for d in shape)
    words = _fast_path(key, shape)
    if words is None:
        return jax.random.bits(key, shape)
    n = lax.iota(np.uint32, math.prod(shape)).reshape(shape)
    x0, x1 = threefry2x32(words[0], words[1], jnp.zeros_like(n), n)
    return x0 ^ x1


@functools.partial(jax.jit, static_argnames=("shape", "dtype"))
def uniform(key: Array, shape: Sequence[int] = (), dtype=jnp.float32, minval=0.0, maxval=1.0) -> Array:
    """Uniform floats in [minval, maxval): equal to ``jax.random.uniform`` (float32)."""
    shape = tuple(int(d) for d in shape)
    if jnp.dtype(dtype) != jnp.float32 or _fast_path(key, shape) is None:
        return jax.random.uniform(key, shape, dtype, minval, maxval)
    minval = lax.convert_element_type(minval, np.float32)
    maxval = lax.convert_element_type(maxval, np.float32)
    b = bits(key, shape)
    nmant = 23
    one = np.array(1.0, np.float32).view(np.uint32)
    float_bits = lax.shift_right_logical(b, np.uint32(32 - nmant)) | one
    floats = lax.bitcast_convert_type(float_bits, np.float32) - np.float32(1.0)
    return lax.max(minval, floats * (maxval - minval) + minval)


@functools.partial(jax.jit, static_argnames=("shape", "dtype"))
def normal(key: Array, shape: Sequence[int] = (), dtype=jnp.float32) -> Array:
    """Standard normal floats: equal to ``jax.random.normal(key, shape, dtype)`` (real float32).

    The same inverse-CDF transform as JAX: sqrt(2) erfinv(u), u uniform on (-1, 1)."""
    shape = tuple(int(d) for d in shape)
    if jnp.dtype(dtype) != jnp.float32 or _fast_path(key, shape) is None:
        return jax.random.normal(key, shape, dtype)
    lo = np.nextafter(np.float32(-1.0), np.float32(0.0), dtype=np.float32)
    u = uniform(key, shape, np.float32, lo, np.float32(1.0))
    return np.float32(np.sqrt(2)) * lax.erf_inv(u)


def set_threefry_lowering(unrolled: bool = True) -> bool:
    """Register JAX's CPU lowering of its Threefry-2x32 primitive: ``unrolled`` the 20 rounds
    written out (JAX's lowering for GPU and TPU), otherwise JAX's CPU default, a rolled loop of
    five iterations. Both compute the same bits (``tests/test_fast_kernels.py``); programs
    compiled before the call keep the lowering they were compiled with. Returns False, changing
    nothing, where this JAX does not name the two lowerings as the pinned one does: the rolled
    loop then stays."""
    rule = getattr(_threefry, "_threefry2x32_lowering_rule" if unrolled else "_threefry2x32_cpu_lowering_rule", None)
    primitive = getattr(_threefry, "threefry2x32_p", None)
    if rule is None or primitive is None:
        return False
    _mlir.register_lowering(primitive, rule, platform="cpu")
    _lowering["unrolled"] = unrolled
    return True


def threefry_unrolled() -> bool:
    """Whether :func:`set_threefry_lowering` last registered the unrolled lowering."""
    return _lowering["unrolled"]


def apply_if_requested(environ=None) -> bool:
    """``import dpdjax``'s call: :func:`set_threefry_lowering` when ``DPDJAX_UNROLLED_THREEFRY=1``
    (in ``environ``, default ``os.environ``); whether it registered the unrolled lowering."""
    env = os.environ if environ is None else environ
    return env.get(UNROLLED_ENV, "") == "1" and set_threefry_lowering(True)
