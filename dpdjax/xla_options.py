"""XLA:CPU without YNNPACK fusions: per program where it is measured faster, process-wide on request.

jaxlib 0.10's XLA:CPU hands reductions, with the elementwise work fused into them, to YNNPACK
library fusions by default (``--xla_cpu_experimental_ynn_fusion_type`` lists the fusion types;
an empty list turns them all off). Whether XLA's own loop emitter is faster depends on the
program, and for some of dpdjax's programs on the day as well (``python -m benchmarks.xla_options``
measures every workload both ways in fresh processes, alternating; ``benchmarks/README.md`` has
the figures and the machine):

* the batched closed-form bound :func:`dpdjax.crlb.error_bounds` (small reductions over
  stations and regions next to long elementwise chains) ran 2.4-2.9x faster without them on
  2026-12-20 (about 4x on an earlier day), and ``jax.vmap`` of ``error_bound`` 3.8-4.6x;
* on the same day the gradients of those bounds ran 0.61-0.90x as fast without them, the fast
  environment step 0.81-0.88x and the ``paper_fast`` training update 0.92-0.96x; the ``paper``
  update 0.89x in one run and 1.20x in the other (an earlier day's measurement had put the
  training updates 1.1-1.4x faster).

So dpdjax does not change XLA's defaults for a whole process. It compiles the one program that
gains on every measurement, :func:`dpdjax.crlb.error_bounds`, with :data:`NO_YNN_FUSIONS` as a
per-program compiler option when it is called directly (:func:`jit_without_ynn_fusions`; JAX
accepts compiler options on top-level programs only, so inside another ``jax.jit``,
``jax.grad`` or ``jax.vmap`` it is the plain program, compiled with the caller's options). A
user who wants the option everywhere calls :func:`apply` before the first JAX computation (or sets
``XLA_FLAGS`` to :data:`OPTION`; ``DPDJAX_NO_YNN_FUSIONS=1`` makes ``import dpdjax`` call it).
The option changes how XLA:CPU schedules reductions, so results can differ from XLA's defaults
in the last bits of float32 (another summation order), never more; other backends ignore it.
jax and jaxlib are pinned (pyproject.toml): a jaxlib without the option rejects the per-program
option at compile time, which ``tests/test_xla_options.py`` would show at once.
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


def jit_without_ynn_fusions(fun: Callable) -> Callable:
    """``jax.jit(fun)``, compiled with :data:`NO_YNN_FUSIONS` when called outside any JAX
    transformation, and the plain ``jax.jit(fun)`` (the caller's options) inside one (JAX refuses
    compiler options on a nested ``jit``). The two are the same computation; the wrapper's
    ``tuned`` and ``plain`` attributes are the two jitted functions (for ``.lower`` and tests)."""
    plain = jax.jit(fun)
    tuned = jax.jit(fun, compiler_options=NO_YNN_FUSIONS)

    @functools.wraps(fun)
    def call(*args, **kwargs):
        return (tuned if _core.trace_state_clean() else plain)(*args, **kwargs)

    call.plain, call.tuned = plain, tuned
    return call


def in_effect() -> bool:
    """Whether this process's XLA_FLAGS carry :data:`OPTION` (the value XLA read at start-up)."""
    return any(tok == OPTION for tok in os.environ.get("XLA_FLAGS", "").split())
