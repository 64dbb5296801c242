"""A user's own map: what ``World.from_file`` reads, from a JSON file of low-SNR bumps or from an
``.npz`` grid of the noise rise (``World.from_file``, ``python -m dpdjax.evaluate --map``).

JSON (every length in metres, the unit in the name)::

    {"extent_m": 10000, "emitter_m": [x, y], "forbidden_radius_m": 1000,
     "regions": [{"centre_m": [x, y], "std_m": [s1, s2], "angle_deg": a, "peak_db": p}, ...],
     "n_stations": 3}

``regions`` are ``World.create``'s rows (anisotropic Gaussian bumps of noise rise: centre,
standard deviations along the principal axes, the first axis's angle from +x, peak rise);
optional too are ``World.create``'s other arguments under their own names, with the unit as
a suffix: ``n_bins``, ``bin_spacing_hz``, ``n_snapshots``, ``snr_db``, ``carrier_hz``,
``n_elements``, ``ref_distance_m``, ``waveform_seed``. ``n_stations`` (optional) says which
station count the map is meant for: a run of another count refuses it. Several emitters:
``extra_emitters_m`` [[x, y], ...] lists the emitters beside ``emitter_m`` and
``emitter_correlation`` (default 0.5) their waveforms' correlation (``World.with_emitters``); a
run trained for another number of emitters refuses the map.

NPZ: arrays ``noise_db`` [ny, nx] (the noise rise in dB on a regular grid of nodes covering
the map: row j at y = -h + 2h j / (ny - 1), column i at x = -h + 2h i / (nx - 1), h = extent/2;
ny, nx >= 2; interpolated bilinearly, :func:`dpdjax.physics.bilinear`), ``extent_m``,
``emitter_m`` [2], ``forbidden_radius_m``, and optionally ``n_stations``, ``extra_emitters_m``
[H-1, 2] and the scalars above.

Every problem is a :class:`~dpdjax.errors.UsageError` naming the file and the field.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Dict, NamedTuple, Optional

import numpy as np

from dpdjax.errors import UsageError

REQUIRED = ("extent_m", "emitter_m", "forbidden_radius_m")
# file field -> World.create argument, for the optional scalars
OPTIONAL = {"n_bins": "n_bins", "bin_spacing_hz": "bin_spacing_hz", "n_snapshots": "n_snapshots",
            "snr_db": "snr_db", "carrier_hz": "carrier_hz", "n_elements": "n_elements",
            "ref_distance_m": "ref_distance", "waveform_seed": "waveform_seed"}
INTEGER_FIELDS = ("n_bins", "n_snapshots", "n_elements", "waveform_seed", "n_stations")
REGION_FIELDS = ("centre_m", "std_m", "angle_deg", "peak_db")
EMITTER_FIELDS = ("extra_emitters_m", "emitter_correlation")
DEFAULT_CORRELATION = 0.5  # physics.DEFAULT_EMITTER_CORRELATION (physics imports this module)


def _number(where: str, value: Any, *, integer: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise UsageError(f"{where}: must be a number, got {value!r}")
    if not math.isfinite(float(value)):
        raise UsageError(f"{where}: must be finite, got {value!r}")
    if integer and float(value) != int(value):
        raise UsageError(f"{where}: must be an integer, got {value!r}")
    return int(value) if integer else float(value)


def _pair(where: str, value: Any) -> tuple:
    arr = np.asarray(value, dtype=object)
    if arr.shape != (2,):
        raise UsageError(f"{where}: must be a pair [x, y], got {value!r}")
    return tuple(_number(f"{where}[{i}]", v) for i, v in enumerate(arr))


def _regions(prefix: str, rows: Any) -> list:
    if not isinstance(rows, list):
        raise UsageError(f"{prefix}regions: must be a list of objects, got {type(rows).__name__}")
    out = []
    for i, r in enumerate(rows):
        where = f"{prefix}regions[{i}]"
        if not isinstance(r, dict):
            raise UsageError(f"{where}: must be an object with {list(REGION_FIELDS)}, got {r!r}")
        missing = [k for k in REGION_FIELDS if k not in r]
        extra = sorted(set(r) - set(REGION_FIELDS))
        if missing or extra:
            raise UsageError(f"{where}: " + (f"missing {missing}" if missing else f"unknown fields {extra}"))
        cx, cy = _pair(f"{where}.centre_m", r["centre_m"])
        s1, s2 = _pair(f"{where}.std_m", r["std_m"])
        if s1 <= 0 or s2 <= 0:
            raise UsageError(f"{where}.std_m: must be > 0 m, got {[s1, s2]}")
        peak = _number(f"{where}.peak_db", r["peak_db"])
        if peak < 0:
            raise UsageError(f"{where}.peak_db: must be >= 0 dB, got {peak}")
        out.append((cx, cy, s1, s2, _number(f"{where}.angle_deg", r["angle_deg"]), peak))
    return out


class MapSpec(NamedTuple):
    """A parsed map file: ``World.create``'s keyword arguments, the noise grid (``.npz``) or None,
    the declared station count or None, the prefix that names the file in errors, and the
    further emitters [(x, y), ...] (empty for one) with their waveforms' correlation."""

    kwargs: Dict[str, Any]
    noise_db: Optional[np.ndarray]
    n_stations: Optional[int]
    prefix: str
    extra_emitters: tuple = ()
    correlation: float = DEFAULT_CORRELATION


# World.create argument -> the file's field, for its errors
_FILE_FIELDS = {v: k for k, v in OPTIONAL.items()} | {"extent": "extent_m", "emitter": "emitter_m",
                                                       "forbidden_radius": "forbidden_radius_m",
                                                       "extra_emitters": "extra_emitters_m",
                                                       "correlation": "emitter_correlation"}


def file_error(spec: MapSpec, error: ValueError) -> UsageError:
    """``World.create``'s error (``"field: message"``) renamed to the file's field."""
    field, _, msg = str(error).partition(": ")
    return UsageError(f"{spec.prefix}{_FILE_FIELDS.get(field, field)}: {msg}")


def _spec(prefix: str, fields: Dict[str, Any], regions: list, grid: Optional[np.ndarray]) -> MapSpec:
    kwargs = {}
    for key, arg in OPTIONAL.items():
        if key in fields:
            kwargs[arg] = _number(prefix + key, fields[key], integer=key in INTEGER_FIELDS)
    kwargs.update(emitter=_pair(prefix + "emitter_m", fields["emitter_m"]),
                  regions=np.asarray(regions, float).reshape(-1, 6), extent=_number(prefix + "extent_m", fields["extent_m"]),
                  forbidden_radius=_number(prefix + "forbidden_radius_m", fields["forbidden_radius_m"]))
    n = None
    if "n_stations" in fields:
        n = _number(prefix + "n_stations", fields["n_stations"], integer=True)
        if n < 2:
            raise UsageError(f"{prefix}n_stations: must be >= 2, got {n}")
    extra = fields.get("extra_emitters_m", [])
    if not isinstance(extra, (list, tuple)):
        raise UsageError(f"{prefix}extra_emitters_m: must be a list of pairs [x, y], got {extra!r}")
    extra = tuple(_pair(f"{prefix}extra_emitters_m[{i}]", e) for i, e in enumerate(extra))
    rho = _number(prefix + "emitter_correlation", fields.get("emitter_correlation", DEFAULT_CORRELATION))
    return MapSpec(kwargs=kwargs, noise_db=grid, n_stations=n, prefix=prefix, extra_emitters=extra, correlation=rho)


def _check_fields(prefix: str, fields: Dict[str, Any], allowed) -> None:
    missing = [k for k in REQUIRED if k not in fields]
    if missing:
        raise UsageError(f"{prefix}{missing[0]}: missing (required: {list(REQUIRED)})")
    extra = sorted(set(fields) - set(allowed))
    if extra:
        raise UsageError(f"{prefix}{extra[0]}: unknown field (known: {sorted(allowed)})")


def read_map(path) -> MapSpec:
    """Parse a map file (module docstring): ``.npz`` by its suffix, JSON otherwise."""
    path = Path(path)
    prefix = f"{path}: "
    if not path.is_file():
        raise UsageError(f"map: no such file {path}")
    if path.suffix == ".npz":
        return _read_npz(path, prefix)
    try:
        fields = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UsageError(f"{prefix}not valid JSON ({e})") from None
    if not isinstance(fields, dict):
        raise UsageError(f"{prefix}must hold a JSON object, got {type(fields).__name__}")
    _check_fields(prefix, fields, set(REQUIRED) | set(OPTIONAL) | set(EMITTER_FIELDS) | {"regions", "n_stations"})
    return _spec(prefix, fields, _regions(prefix, fields.get("regions", [])), None)


def _read_npz(path: Path, prefix: str) -> MapSpec:
    try:
        with np.load(path, allow_pickle=False) as z:
            fields = {k: z[k] for k in z.files}
    except (ValueError, OSError) as e:
        raise UsageError(f"{prefix}not a readable .npz ({e})") from None
    _check_fields(prefix, fields, set(REQUIRED) | set(OPTIONAL) | set(EMITTER_FIELDS) | {"noise_db", "n_stations"})
    if "noise_db" not in fields:
        raise UsageError(f"{prefix}noise_db: missing (an [ny, nx] grid of the noise rise in dB)")
    grid = np.asarray(fields.pop("noise_db"))
    if grid.ndim != 2 or min(grid.shape) < 2 or not np.issubdtype(grid.dtype, np.number):
        raise UsageError(f"{prefix}noise_db: must be a numeric [ny, nx] grid with ny, nx >= 2, got shape {grid.shape}")
    if not np.all(np.isfinite(grid)) or np.any(grid < 0):
        raise UsageError(f"{prefix}noise_db: must be finite and >= 0 dB")
    scalars = {k: (v.tolist() if k in ("emitter_m", "extra_emitters_m") or v.size != 1 else v.item())
               for k, v in fields.items()}
    return _spec(prefix, scalars, [], grid.astype(np.float32))


def save_world_json(path, world, *, n_stations: Optional[int] = None) -> None:
    """Write ``world``'s bumps in the JSON form (the inverse of ``World.from_file`` for worlds
    made of bumps with the default signal parameters: a template for a user's map)."""
    if world.noise_grid is not None:
        raise UsageError("world: has a noise grid; the JSON form holds bumps only")
    rows = [dict(centre_m=[float(c[0]), float(c[1])], std_m=[float(s[0]), float(s[1])],
                 angle_deg=float(np.rad2deg(a)), peak_db=float(p))
            for c, s, a, p in zip(np.asarray(world.region_centres), np.asarray(world.region_scales),
                                  np.asarray(world.region_angles), np.asarray(world.region_db))]
    d = dict(extent_m=world.extent, emitter_m=[float(x) for x in np.asarray(world.emitter)],
             forbidden_radius_m=world.forbidden_radius, regions=rows)
    if world.extra_emitters is not None:
        d["extra_emitters_m"] = np.asarray(world.extra_emitters, float).tolist()
    if n_stations is not None:
        d["n_stations"] = int(n_stations)
    Path(path).write_text(json.dumps(d, indent=1) + "\n")
