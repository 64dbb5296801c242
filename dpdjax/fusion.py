"""Fusion boundaries for XLA's CPU backend: values computed once and stored.

XLA fuses an element-wise producer into each of its consumers. That is usually right, but on
the CPU backend it goes wrong for the environment's expensive producers: the Threefry hash and
erfinv of the normal draws, or the phase factors of the array response, recomputed inside
every consumer, or merged with them into one large loop that XLA does not vectorise (seen in
``benchmarks/breakdown.py``: the DPD statistic's mean + noise took 14.8 us per episode-step as
one fusion and 3.4 us with its two parts stored first, the same numbers), or the tracker's six
Horner sums evaluated once per entry of the Newton step's Hessian and gradient
(``dpdjax.estimator._stored``). :func:`materialized` stores a function's outputs so that they
cannot be fused into what reads them. The stored values are the ones the function computes,
bit for bit (``tests/test_fast_kernels.py``); the consumers, compiled into other fusions, may
round differently in the last bit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def materialized(fn):
    """``fn()``'s outputs (any pytree of arrays), computed once and stored: the first trip of a
    two-trip loop (the second passes the carry through).

    A loop's outputs cannot be fused into their consumers, while
    ``jax.lax.optimization_barrier`` did not survive to XLA's fusion passes on CPU here. The
    loop is differentiable in forward and reverse mode (``tests/test_fast_kernels.py``)."""
    zeros = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(fn))
    return jax.lax.fori_loop(0, 2, lambda i, carry: jax.lax.cond(i == 0, fn, lambda: carry), zeros)
