"""The XLA:CPU option dpdjax sets for itself before JAX starts its CPU backend.

jaxlib 0.10's XLA:CPU hands reductions, with the elementwise work fused into them, to YNNPACK
library fusions by default. On dpdjax's programs (small reductions over stations, regions,
bins and elements, next to long elementwise chains) these run slower than XLA's own loop
emitter: the batched closed-form bound 4.7x slower, a training update of the ``paper`` and
``paper_fast`` presets 1.4x slower (``python -m benchmarks.xla_options``, which measures every
workload both ways; the figures and the machine are in ``benchmarks/README.md``). So importing
dpdjax appends

    --xla_cpu_experimental_ynn_fusion_type=

(no YNNPACK fusion type enabled) to ``XLA_FLAGS``, unless

* ``XLA_FLAGS`` already names ``--xla_cpu_experimental_ynn_fusion_type`` (the user's own choice
  stands), or
* ``DPDJAX_KEEP_XLA_DEFAULTS=1`` is set (XLA's defaults, e.g. to compare them).

XLA reads ``XLA_FLAGS`` once, when the first JAX computation starts the backend. If that
happened before dpdjax was imported, the option cannot take effect any more and
:func:`apply` warns; import dpdjax before running JAX code, or set the flag yourself. The
option changes how XLA:CPU schedules reductions, so results can differ in the last bits of
float32 from XLA's defaults (a different summation order), never more. It does nothing on
other backends.
"""

from __future__ import annotations

import os
import warnings
from typing import MutableMapping

# Importing JAX does not start its backend: XLA reads XLA_FLAGS when the first computation does.
from jax._src import xla_bridge as _xla_bridge

FLAG = "--xla_cpu_experimental_ynn_fusion_type"
OPTION = FLAG + "="  # an empty list of fusion types: none goes to YNNPACK
KEEP_ENV = "DPDJAX_KEEP_XLA_DEFAULTS"


def _backend_started() -> bool:
    query = getattr(_xla_bridge, "backends_are_initialized", None)  # absent: assume not started
    return bool(query()) if query is not None else False


def apply(environ: MutableMapping[str, str] | None = None) -> str:
    """Append :data:`OPTION` to ``environ["XLA_FLAGS"]`` (default ``os.environ``) unless the user
    chose otherwise. Returns what happened: ``"set"`` (appended), ``"user"`` (``XLA_FLAGS`` names
    the flag already), ``"kept"`` (``DPDJAX_KEEP_XLA_DEFAULTS=1``) or ``"too late"`` (JAX's
    backend had started: nothing changed, with a warning)."""
    env = os.environ if environ is None else environ
    flags = env.get("XLA_FLAGS", "")
    if FLAG in flags:
        return "user"
    if env.get(KEEP_ENV, "") == "1":
        return "kept"
    if environ is None and _backend_started():
        warnings.warn(f"dpdjax was imported after JAX started its backend, so XLA:CPU keeps its YNNPACK "
                      f"reduce fusions (slower for dpdjax's programs, see dpdjax.xla_options); import dpdjax "
                      f"before running JAX code, or set XLA_FLAGS={OPTION}", RuntimeWarning, stacklevel=3)
        return "too late"
    env["XLA_FLAGS"] = f"{flags} {OPTION}".strip()
    return "set"


def in_effect() -> bool:
    """Whether this process's XLA_FLAGS carry :data:`OPTION` (the value XLA read at start-up)."""
    return any(tok == OPTION for tok in os.environ.get("XLA_FLAGS", "").split())
