"""The geometry-baseline suite (:func:`dpdjax.baselines.suite.run_suite`) cached on disk: an
experiment that is run again (another ``--compare``, a re-plot) does not redo its baselines."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Dict, Sequence

import numpy as np

from dpdjax.baselines.suite import SuiteBudget, SuiteResult, run_suite
from dpdjax.runio import jsonable

FIELDS = ("stations", "bound_true", "bound_empirical", "in_low_snr")


def suite_cached(cache: Path, key: dict, worlds, n_stations: int, budget: SuiteBudget, methods: Sequence[str], *,
                 fast_compile: bool = False, objective: str = "mean") -> Dict[str, SuiteResult]:
    """:func:`run_suite` of ``methods`` on ``worlds``, stored in CACHE/suite-<digest>.npz, the
    digest of ``key`` (a JSON-able description of the worlds, station count, budget and methods:
    the caller's, so that the same experiment finds its own file)."""
    digest = hashlib.sha256(json.dumps(jsonable(key), sort_keys=True).encode()).hexdigest()[:12]
    path = Path(cache) / f"suite-{digest}.npz"
    if path.exists():
        with np.load(path) as z:
            walls = json.loads(str(z["walls"]))
            return {m: SuiteResult(*(z[f"{i}/{f}"] for f in FIELDS), compile_s=walls[m][0], run_s=walls[m][1])
                    for i, m in enumerate(methods)}
    res = run_suite(worlds, n_stations, budget, methods, fast_compile=fast_compile, objective=objective)
    arrays = {f"{i}/{f}": getattr(res[m], f) for i, m in enumerate(methods) for f in FIELDS}
    walls = {m: (res[m].compile_s, res[m].run_s) for m in methods}
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, walls=json.dumps(walls), **arrays)
    tmp.replace(path)
    return res
