"""The benchmarks' NumPy baselines compute what dpdjax computes, and the suite runs end to end."""

import json
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import numpy_reference as ref
from benchmarks.run import QUICK, expected_rows
from conftest import random_scene
from dpdjax.crlb import crlb, error_bound
from dpdjax.estimator import dpd_cost
from dpdjax.physics import World, mean_signal, synthesize

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# One shape for the random scenes (the CRLB benchmark's): each new shape costs compiles.
SHAPE = dict(L=3, M=4, J=32, K=8)


def rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def test_numpy_eq15_equals_dpdjax_crlb_and_error_bound(x64):
    both = jax.jit(lambda sc: (crlb(sc), error_bound(sc)))
    for i in range(4):
        sc = random_scene(jax.random.PRNGKey(40 + i), **SHAPE)
        bound, eb = both(sc)
        assert rel(ref.crlb_eq15(ref.from_scenario(sc)), bound) <= 1e-8
        assert abs(ref.error_bound_eq15(ref.from_scenario(sc)) / float(eb) - 1) <= 1e-8


def test_numpy_world_scenario_and_bound_equal_dpdjax(x64):
    """The route the CRLB benchmark times: station positions -> scenario -> bound."""
    world = World.create(n_elements=4)
    nworld = ref.from_world(world)
    stations = jax.random.uniform(jax.random.PRNGKey(5), (3, 2), minval=-5e3, maxval=5e3)
    sc, nsc = jax.jit(world.scenario)(stations), ref.scenario_from_world(nworld, np.asarray(stations))
    for field in ("array_angles", "gains", "noise_var"):
        assert rel(getattr(nsc, field), getattr(sc, field)) <= 1e-12, field
    assert abs(ref.bound_of_stations(nworld, np.asarray(stations)) / float(error_bound(sc)) - 1) <= 1e-8


def test_numpy_dpd_cost_equals_dpdjax(x64):
    points = jax.random.uniform(jax.random.PRNGKey(7), (64, 2), minval=-5e3, maxval=5e3)
    world = World.default()
    scenes = [random_scene(jax.random.PRNGKey(8), **SHAPE),  # non-constant modulus, random gains
              world.scenario(jnp.array([[3000.0, 200.0], [-2500.0, 2000.0], [-300.0, -3500.0]]))]
    cost = jax.jit(lambda k, sc, pts: (lambda z: (z, dpd_cost(z, sc, pts)))(synthesize(k, sc)))
    for i, sc in enumerate(scenes):
        z, c = cost(jax.random.PRNGKey(9 + i), sc, points)
        np.testing.assert_allclose(ref.dpd_cost(np.asarray(z), ref.from_scenario(sc), np.asarray(points)), c,
                                   rtol=1e-6)


def test_numpy_estimator_recovers_the_emitter_from_noise_free_data(x64):
    world = World.create(emitter=(1234.5, -2345.6))  # off the 100 m grid
    sc = world.scenario(jnp.array([[4000.0, 3000.0], [-3500.0, 1000.0], [500.0, 4500.0]]))
    h = world.half_extent
    p = ref.estimate(np.asarray(jax.jit(mean_signal)(sc)), ref.from_scenario(sc), bounds=((-h, h), (-h, h)),
                     resolution=100.0)
    assert np.linalg.norm(p - np.asarray(world.emitter)) < 1.0


def test_quick_benchmark_run_writes_the_rows(tmp_path):
    out = tmp_path / "results.json"
    # The train group (two more trainer compiles, ~1 min of the suite) runs in the full suite only.
    groups = ("crlb", "dpd", "env")
    proc = subprocess.run([sys.executable, "-m", "benchmarks.run", "--quick", "--only", *groups, "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    result = json.loads(out.read_text())
    for key in ("cpu", "cores", "jax", "device", "date", "loadavg_start", "loadavg_end"):
        assert key in result["machine"], key
    rows = {r["name"]: r for r in result["rows"]}
    assert [r["name"] for r in result["rows"]] == expected_rows(QUICK, groups)
    for r in result["rows"]:
        assert math.isfinite(r["dpdjax"]) and r["dpdjax"] > 0, r
        assert math.isfinite(r["baseline"]) and r["baseline"] > 0, r  # every row of these groups has one
        np.testing.assert_allclose(r["ratio"], r["dpdjax"] / r["baseline"], rtol=1e-12, err_msg=r["name"])
        want = {"ratio": r["ratio"], "absolute": r["dpdjax"], None: None}[r["target_kind"]]
        assert r["met"] == (None if want is None else want >= r["target_value"]), r
    # Each throughput is the work done over the best time it reports.
    e = rows["crlb_error_bound"]["extra"]
    np.testing.assert_allclose(rows["crlb_error_bound"]["dpdjax"], e["geometries"] / e["seconds"], rtol=1e-12)
    np.testing.assert_allclose(rows["crlb_error_bound"]["baseline"], 1 / e["numpy_s_per_geometry"], rtol=1e-12)
    e = rows["dpd_estimate"]["extra"]
    np.testing.assert_allclose(rows["dpd_estimate"]["dpdjax"], e["realisations"] / e["seconds"], rtol=1e-12)
    for n in QUICK.env_n_envs:
        r = rows[f"env_steps_{n}"]
        np.testing.assert_allclose(r["dpdjax"], n * r["extra"]["steps"] / r["extra"]["seconds"], rtol=1e-12)
        np.testing.assert_allclose(r["baseline"], r["extra"]["baseline"]["env_steps_per_s"], rtol=1e-12)
    # float32 dpdjax against the float64 references
    assert rows["crlb_error_bound"]["extra"]["max_rel_diff_vs_numpy"] < 1e-4
    assert rows["crlb_gradient"]["extra"]["max_rel_diff_vs_numpy"] < 1e-2
    assert rows["dpd_cost"]["extra"]["max_rel_diff_vs_numpy"] < 1e-4
    assert e["max_estimate_diff_same_subset_m"] < 1.0  # equal accuracy: the same estimates
