"""dpdjax's XLA:CPU compile options: measured, per program where they gain, process-wide on request.

Two options of jaxlib 0.10's XLA:CPU are measured here (``python -m benchmarks.xla_options``
times every workload with and without the first in fresh processes, alternating;
``benchmarks/README.md`` has the figures and the machine):

* ``--xla_cpu_experimental_ynn_fusion_type=`` (:data:`OPTION`, :data:`NO_YNN_FUSIONS`): by
  default XLA:CPU hands reductions, with the elementwise work fused into them, to YNNPACK
  library fusions; an empty list of fusion types turns them all off. On 2026-12-20 it made the
  former ``error_bounds`` (then written with small reductions over stations and regions) 2.4-2.9x
  faster and ``jax.vmap`` of ``error_bound`` 3.8-4.6x, but the gradients of those bounds ran
  0.61-0.90x as fast, the fast environment step 0.81-0.88x and the ``paper_fast`` training
  update 0.92-0.96x (the ``paper`` update 0.89x in one run, 1.20x in the other). So it is not
  set unless asked for: :func:`apply` before the first JAX computation, ``XLA_FLAGS`` set to
  :data:`OPTION`, or ``DPDJAX_NO_YNN_FUSIONS=1``, which makes ``import dpdjax`` call it.
  ``error_bounds`` now writes its sums out and compiles to elementwise loops that XLA does not
  hand to YNNPACK, so the option no longer changes its program; measured again after that
  change (13:48 UTC), the option made ``jax.vmap(error_bound)`` 2.70x and the reference
  environment 1.21x faster, the fast environment 0.73x and the ``paper`` update 0.88x.
* ``xla_cpu_prefer_vector_width=512`` (:data:`WIDE_VECTORS`): LLVM's preferred vector width for
  XLA's loops (256 bits by default). On an AVX-512 machine the batched bound
  :func:`dpdjax.crlb.error_bounds` runs ~1.45x faster with it (66.6 against 95.7 us for 4096
  geometries on one core, 2026-12-20), so that one program is compiled with it, as a
  per-program compiler option, when it is called directly (:func:`jit_with_options`; JAX
  accepts compiler options on top-level programs only, so inside another ``jax.jit``,
  ``jax.grad`` or ``jax.vmap`` it is the plain program, compiled with the caller's options).
  For the whole process (``XLA_FLAGS=--xla_cpu_prefer_vector_width=512``) it changed no other
  workload measurably (0.83-1.07x, the same run), so it is set for that one program only. On a
  machine without 512-bit vectors the hint changes nothing.

Both change how XLA:CPU compiles, not what it computes: results can differ from XLA's defaults
in the last bits of float32 (another order of operations), never more; other backends ignore
them. jax and jaxlib are pinned (pyproject.toml): a jaxlib without an option rejects it at
compile time, which ``tests/test_xla_options.py`` would show at once.
"""

from __future__ import annotations

import functools
import os
import warnings
from typing import Callable, Dict, MutableMapping

import jax
from jax._src import core as _core
# Importing JAX does not start its backend: XLA reads XLA_FLAGS when the first computation does.
from jax._src import xla_bridge as _xla_bridge

FLAG = "--xla_cpu_experimental_ynn_fusion_type"
OPTION = FLAG + "="  # an empty list of fusion types: none goes to YNNPACK
NO_YNN_FUSIONS: Dict[str, str] = {FLAG.lstrip("-"): ""}
"""The same choice as a per-program compiler option, for ``jax.jit(..., compiler_options=...)``."""
WIDE_VECTORS: Dict[str, int] = {"xla_cpu_prefer_vector_width": 512}
"""LLVM's preferred vector width for XLA:CPU's loops, as a per-program compiler option."""
IMPORT_ENV = "DPDJAX_NO_YNN_FUSIONS"  # "1": ``import dpdjax`` calls :func:`apply`
KEEP_ENV = "DPDJAX_KEEP_XLA_DEFAULTS"  # "1": :func:`apply` changes nothing


def _backend_started() -> bool:
    query = getattr(_xla_bridge, "backends_are_initialized", None)  # absent: assume not started
    return bool(query()) if query is not None else False


def apply(environ: MutableMapping[str, str] | None = None) -> str:
    """Append :data:`OPTION` to ``environ["XLA_FLAGS"]`` (default ``os.environ``): no YNNPACK
    fusion in any program this process compiles. Returns what happened: ``"set"`` (appended),
    ``"user"`` (``XLA_FLAGS`` names the flag already: the user's value stands), ``"kept"``
    (``DPDJAX_KEEP_XLA_DEFAULTS=1``) or ``"too late"`` (JAX's backend had started, so XLA has
    read its flags: nothing changed, with a warning)."""
    env = os.environ if environ is None else environ
    flags = env.get("XLA_FLAGS", "")
    if FLAG in flags:
        return "user"
    if env.get(KEEP_ENV, "") == "1":
        return "kept"
    if environ is None and _backend_started():
        warnings.warn(f"JAX's backend has started, so XLA:CPU keeps its YNNPACK fusions in this process; "
                      f"call dpdjax.xla_options.apply() before running JAX code, or set XLA_FLAGS={OPTION}",
                      RuntimeWarning, stacklevel=3)
        return "too late"
    env["XLA_FLAGS"] = f"{flags} {OPTION}".strip()
    return "set"


def apply_if_requested(environ: MutableMapping[str, str] | None = None) -> str:
    """:func:`apply` when ``DPDJAX_NO_YNN_FUSIONS=1``; otherwise ``"not requested"`` and nothing changes."""
    env = os.environ if environ is None else environ
    return apply(environ) if env.get(IMPORT_ENV, "") == "1" else "not requested"


def jit_with_options(options: Dict[str, object]) -> Callable[[Callable], Callable]:
    """A decorator: ``jax.jit(fun)``, compiled with the compiler ``options`` when called outside
    any JAX transformation, and the plain ``jax.jit(fun)`` (the caller's options) inside one (JAX
    refuses compiler options on a nested ``jit``). The two are the same computation; the
    wrapper's ``tuned`` and ``plain`` attributes are the two jitted functions (for ``.lower``
    and tests)."""
    def wrap(fun: Callable) -> Callable:
        plain = jax.jit(fun)
        tuned = jax.jit(fun, compiler_options=dict(options))

        @functools.wraps(fun)
        def call(*args, **kwargs):
            return (call.tuned if _core.trace_state_clean() else call.plain)(*args, **kwargs)

        call.plain, call.tuned = plain, tuned
        return call
    return wrap


def in_effect() -> bool:
    """Whether this process's XLA_FLAGS carry :data:`OPTION` (the value XLA read at start-up)."""
    return any(tok == OPTION for tok in os.environ.get("XLA_FLAGS", "").split())
