"""The benchmarks' NumPy baselines compute what dpdjax computes, and the suite runs end to end."""

import json
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import numpy_reference as ref
from benchmarks.run import QUICK, expected_rows
from conftest import random_scene
from dpdjax.crlb import crlb, error_bound, error_bounds
from dpdjax.env import EnvConfig, EnvState, LocationEnv
from dpdjax.estimator import dpd_cost, estimate
from dpdjax.physics import World, mean_signal, response, sample_statistic, synthesize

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


def f64(tree):
    """A pytree's float32 / complex64 leaves as float64 / complex128."""
    up = {jnp.dtype(jnp.float32): jnp.float64, jnp.dtype(jnp.complex64): jnp.complex128}
    return jax.tree_util.tree_map(lambda x: x.astype(up.get(x.dtype, x.dtype)), tree)


# The same-algorithm baselines (rows *_numpy_same): in float64 they equal dpdjax's float64 results
# to rounding, which checks that they compute the same algorithm, not just similar numbers.
def test_numpy_closed_form_bounds_and_gradients_equal_dpdjax(x64):
    world = f64(World.create(n_elements=4))
    nworld = ref.from_world(world)
    rng = np.random.default_rng(0)
    stations = rng.uniform(-5e3, 5e3, (64, 3, 2))
    stations[0, 0] = 0.0  # a station at the centre (the axis rule's guard)
    stations[1, 1] = world.emitter  # and one on the emitter (range floors)
    bound_of = lambda s, w: error_bound(w.scenario(s))
    fns = jax.jit(jax.vmap(lambda s, w: (bound_of(s, w), jax.grad(bound_of)(s, w)), in_axes=(0, None)))
    b, g = (np.asarray(x) for x in fns(jnp.asarray(stations), world))
    b_np = ref.error_bounds_closed_form(nworld, stations)
    ok = np.isfinite(b)
    assert np.array_equal(ok, np.isfinite(b_np)) and ok.sum() >= 60
    assert np.max(np.abs(b_np[ok] / b[ok] - 1)) <= 1e-12
    assert abs(ref.bound_of_stations(nworld, stations[5]) / b_np[5] - 1) <= 1e-8  # = eq. 15
    g_np = ref.error_bound_gradients(nworld, stations[2:])  # central differences (1 cm)
    err = np.linalg.norm((g[2:] - g_np).reshape(62, -1), axis=1) / np.linalg.norm(g[2:].reshape(62, -1), axis=1)
    assert np.max(err[np.isfinite(b[2:])]) <= 1e-6
    # the direct form (no gain phase, axes as vectors, geometries minor) is the same bound, and so
    # is dpdjax's batched error_bounds
    b_direct = ref.error_bounds_direct(nworld, stations)
    assert np.array_equal(np.isfinite(b_direct), ok)
    assert np.max(np.abs(b_direct[ok] / b[ok] - 1)) <= 1e-12
    b_batch = np.asarray(error_bounds(world, jnp.asarray(stations)))
    assert np.array_equal(np.isfinite(b_batch), ok)
    assert np.max(np.abs(b_batch[ok] / b_direct[ok] - 1)) <= 1e-12
    b32 = ref.error_bounds_direct(nworld, stations, np.float32)
    assert b32.dtype == np.float32 and np.max(np.abs(b32[ok] / b[ok] - 1)) <= 1e-4
    g_direct = ref.error_bound_gradients(nworld, stations[2:], bounds=ref.error_bounds_direct)
    np.testing.assert_allclose(g_direct, g_np, rtol=1e-6, atol=1e-11)  # differences of 1 cm amplify rounding


def test_numpy_fft_newton_estimator_equals_dpdjax(x64):
    world = f64(World.create(emitter=(1234.5, -2345.6), snr_db=0.0))
    sc = world.scenario(jnp.array([[4000.0, 3000.0], [-3500.0, 1000.0], [500.0, 4500.0]]))
    h = world.half_extent
    bounds = ((-h, h), (-h, h))
    z = jax.vmap(synthesize, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(3), 3), sc)
    p = np.asarray(jax.jit(jax.vmap(lambda zz, s: estimate(zz, s, bounds=bounds), in_axes=(0, None)))(z, sc))
    p_np = ref.estimate_fft_newton(np.asarray(z), ref.from_scenario(sc), bounds=bounds, chunk=2)
    assert np.max(np.abs(p_np - p)) <= 1e-6
    assert np.max(np.linalg.norm(p - np.asarray(world.emitter), axis=1)) < 200.0  # found the peak, not a sidelobe
    np.testing.assert_allclose(ref.estimate_fft_newton(np.asarray(z[0]), ref.from_scenario(sc), bounds=bounds),
                               p[0], atol=1e-6)  # one realisation


def test_numpy_env_step_equals_dpdjax(x64):
    env = LocationEnv(EnvConfig(t_max=10))
    params = f64(env.default_params())
    world, nworld = params.world, ref.from_world(params.world)
    E, L = 16, env.config.n_stations
    rng = np.random.default_rng(1)
    stations = rng.uniform(-5e3, 5e3, (E, L, 2))
    stations[0, 0] = (900.0, 0.0)  # pushed out of the forbidden disc by the move's projection
    estimate0 = rng.normal(0.0, 150.0, (E, 2))
    actions = rng.integers(0, env.config.n_actions, (E, L)).astype(np.int32)
    actions[0, 0] = 0
    t = np.arange(E) % 11  # some episodes end on this step
    state = EnvState(stations=jnp.asarray(stations), estimate=jnp.asarray(estimate0), t=jnp.asarray(t, jnp.int32),
                     bound=jnp.zeros(E))
    keys = jax.random.split(jax.random.PRNGKey(2), E)

    def run(keys, state, actions, params):
        w = params.world
        stat = jax.vmap(lambda k, s, a: sample_statistic(k, w.scenario(env.move(s, a, w))))(keys, state.stations,
                                                                                          actions)
        return jax.vmap(env.step, in_axes=(0, 0, 0, None))(keys, state, actions, params), stat

    (obs, new, reward, done, info), (u, noise_hat) = jax.jit(run)(keys, state, jnp.asarray(actions), params)
    moves = ref.action_displacements(env.config.n_directions, env.config.distances)
    np_state = ref.NpEnvState(stations, estimate0, t, np.zeros(E))
    feats, central, np_new, np_reward, np_done, np_info = ref.env_step_batched(
        nworld, np_state, actions, moves=moves, t_max=env.config.t_max, statistic=(np.asarray(u), np.asarray(noise_hat)))
    np.testing.assert_allclose(np_new.stations, new.stations, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np_new.estimate, new.estimate, rtol=0, atol=1e-6)
    assert np.max(np.linalg.norm(np_new.estimate - estimate0, axis=1)) > 1.0  # the tracker moved
    np.testing.assert_allclose(np_new.bound, new.bound, rtol=1e-12)
    np.testing.assert_allclose(np_reward, reward, rtol=0, atol=1e-12)
    t_col = np.arange(feats.shape[-1]) == 2  # dpdjax's t / t_max is float32 (int32 t) even under x64
    np.testing.assert_allclose(feats[..., ~t_col], np.asarray(obs.agents)[..., ~t_col], rtol=0, atol=1e-9)
    np.testing.assert_allclose(feats[..., t_col], np.asarray(obs.agents)[..., t_col], rtol=0, atol=1e-7)
    np.testing.assert_allclose(central[:, -2:], obs.central[:, -2:], rtol=0, atol=1e-6)  # the estimate / h
    assert np.array_equal(np_new.t, new.t) and np.array_equal(np_done, done) and np_done.any()
    assert np.array_equal(np_info["in_low_snr"], info["in_low_snr"])
    np.testing.assert_allclose(np_info["estimate_error"], info["estimate_error"], rtol=0, atol=1e-6)
    # The NumPy sampler: u ~ CN(b gamma, sigma^2 / S_j I_M), sigma_hat^2 ~ sigma^2 Gamma(dof) / dof.
    n = 4000
    st = np.broadcast_to(stations[3], (n, L, 2))
    angles, gains, noise_var, _ = ref._world_fields(nworld, st)
    u_np, nh_np = ref.sample_statistic_batched(np.random.default_rng(4), nworld, st, angles, gains, noise_var)
    sc = world.scenario(jnp.asarray(stations[3]))
    mean = np.asarray(sc.gains[:, None, None] * response(sc, sc.emitter))
    var = noise_var[0][:, None, None] / np.sum(np.abs(nworld.waveform) ** 2, 1)[:, None]  # [L, J, 1]
    assert np.max(np.abs(u_np.mean(0) - mean) / np.sqrt(var / n)) < 5.0
    np.testing.assert_allclose(np.mean(np.abs(u_np - mean) ** 2 / var, axis=(0, 2, 3)), 1.0, atol=0.02)
    dof = (nworld.waveform.shape[1] - 1) * nworld.waveform.shape[0] * nworld.n_elements
    np.testing.assert_allclose(nh_np.mean(0) / noise_var[0], 1.0, atol=5 * np.sqrt(2.0 / dof / n))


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
        assert r["baseline_kind"] in ("same algorithm", "textbook", "unvectorised"), r
    for name in ("crlb_error_bound_numpy_same", "crlb_gradient_numpy_same", "crlb_error_bounds_numpy_same",
                 "crlb_gradient_batched_numpy_same", "dpd_estimate_numpy_same", "env_steps_numpy_same"):
        assert rows[name]["baseline_kind"] == "same algorithm", name
    # The same-algorithm rows compare with the dpdjax figure of the row they pair with, measured once.
    for same, base in (("crlb_error_bound_numpy_same", "crlb_error_bound"), ("crlb_gradient_numpy_same", "crlb_gradient"),
                       ("crlb_error_bounds_numpy_same", "crlb_error_bounds"),
                       ("crlb_gradient_batched_numpy_same", "crlb_gradient_batched"),
                       ("dpd_estimate_numpy_same", "dpd_estimate")):
        assert rows[same]["dpdjax"] == rows[base]["dpdjax"], same
    e_same = rows["env_steps_numpy_same"]["extra"]
    assert e_same["max_abs_diff_central"] < 1e-4 and e_same["max_rel_diff_bound"] < 1e-4 and e_same["done_equal"]
    assert e_same["max_estimate_diff_m"] < 0.1  # float32 Newton step of up to 200 m against float64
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
    assert rows["crlb_error_bound_numpy_same"]["extra"]["max_rel_diff_vs_numpy"] < 1e-4
    assert rows["crlb_gradient_numpy_same"]["extra"]["max_rel_diff_vs_numpy"] < 1e-2
    assert rows["dpd_estimate_numpy_same"]["extra"]["max_estimate_diff_same_subset_m"] < 1.0
    assert rows["crlb_gradient"]["extra"]["max_rel_diff_vs_numpy"] < 1e-2
    assert rows["crlb_error_bounds"]["extra"]["max_rel_diff_vs_numpy"] < 1e-4
    assert rows["crlb_error_bounds_numpy_same"]["extra"]["max_rel_diff_vs_numpy"] < 1e-4
    assert rows["crlb_gradient_batched_numpy_same"]["extra"]["max_rel_diff_vs_numpy"] < 1e-2
    e_batch = rows["crlb_error_bounds_numpy_same"]["extra"]
    np.testing.assert_allclose(rows["crlb_error_bounds_numpy_same"]["baseline"],
                               e_batch["geometries"] / e_batch["numpy_seconds"], rtol=1e-12)
    assert rows["dpd_cost"]["extra"]["max_rel_diff_vs_numpy"] < 1e-4
    assert e["max_estimate_diff_same_subset_m"] < 1.0  # equal accuracy: the same estimates


def test_env_fast_benchmark_times_the_three_programs(tmp_path):
    """benchmarks.env_fast --quick: the reference, the fast path and the JaxMARL peer, each row's
    throughput the work over its best round, the ratios from the same rounds."""
    from benchmarks import env_fast
    out = tmp_path / "env_fast.json"
    assert env_fast.main(["--quick", "--out", str(out)]) == 0
    rows = {r["program"]: r for r in json.loads(out.read_text())["rows"]}
    assert set(rows) == {"reference", "fast", "jaxmarl_mpe_simple_spread"}
    for r in rows.values():
        assert len(r["round_s"]) == 2 and r["best_s"] == min(r["round_s"])
        np.testing.assert_allclose(r["env_steps_per_s"], r["n_envs"] * r["steps"] / r["best_s"], rtol=1e-12)
        np.testing.assert_allclose(r["vs_reference"], rows["reference"]["best_s"] / r["best_s"], rtol=1e-12)
    assert rows["reference"]["vs_reference"] == 1.0


def test_time_to_quality_curve_points(tmp_path):
    """benchmarks.time_to_quality --quick (the test preset): one greedy evaluation per chunk,
    training wall increasing, first_reach the first point at or below the threshold."""
    from benchmarks import time_to_quality as ttq
    fake_ref = dict(config="reference", seed=7, env_steps_per_s=100.0, final_greedy_bound_m=3.0,
                    points=[dict(update=2, train_wall_s=1.0, greedy_final_bound_m=4.0),
                            dict(update=4, train_wall_s=2.0, greedy_final_bound_m=3.0)])
    earlier = tmp_path / "earlier.json"
    earlier.write_text(json.dumps(dict(preset="test", eval_every=2, updates=4, date="then", runs=[fake_ref])))
    assert ttq.main(["--quick", "--configs", "fast", "--include", str(earlier), "--out", str(tmp_path)]) == 0
    d = json.loads((tmp_path / "time_to_quality.json").read_text())
    included, run = d["runs"]
    assert included["included_from"] == "then" and included["first_reach"] is None  # 3.0 m > 2.939 m
    assert set(d["summary"]) == {"reference", "fast", "fast_vs_reference"}
    ratio = d["summary"]["fast_vs_reference"]["env_steps_per_s_ratio"]
    np.testing.assert_allclose(ratio, run["env_steps_per_s"] / 100.0, rtol=1e-12)
    pts = run["points"]
    assert [p["update"] for p in pts] == [2, 4] and pts[0]["train_wall_s"] < pts[1]["train_wall_s"]
    assert all(np.isfinite(p["greedy_final_bound_m"]) for p in pts)
    assert all(0.0 <= p["greedy_sharing_fraction"] <= 1.0 for p in pts)
    # the lowest step's mean bound is a minimum over the steps, the last step among them
    assert all(p["greedy_lowest_step_bound_m"] <= p["greedy_final_bound_m"] + 1e-6 for p in pts)
    assert (tmp_path / "time_to_quality.png").stat().st_size > 0
    fake = [dict(update=u, train_wall_s=float(u), greedy_final_bound_m=b) for u, b in ((1, 5.0), (2, 2.9), (3, 2.0))]
    assert ttq.first_reach(fake, 2.939) == dict(update=2, train_wall_s=2.0) and ttq.first_reach(fake, 1.0) is None


def test_time_to_quality_successor_is_paper_fast():
    """The successor configuration is the paper_fast preset; its --quick form applies the same
    changes (fields and hyperparameters) to the test preset, with the fast environment."""
    import dataclasses

    from benchmarks import time_to_quality as ttq
    from dpdjax.config import PRESETS
    assert ttq.configuration("paper_fast") == (PRESETS["paper_fast"].config, PRESETS["paper_fast"].hparams)
    changes, hp_changes = ttq.successor_changes()
    assert changes == dict(hidden=32, n_epochs=1, n_minibatches=4, shaping="terminal_bonus")
    assert hp_changes == dict(lr=3e-3)
    assert PRESETS["paper_fast"].config == dataclasses.replace(
        PRESETS["paper"].config, env=PRESETS["paper"].config.env.fast(), n_updates=400, **changes)
    config, hp = ttq.configuration("paper_fast", "test")
    test = PRESETS["test"]
    assert config == dataclasses.replace(test.config, env=test.config.env.fast(), **changes)
    assert hp == dataclasses.replace(test.hparams, lr=3e-3)
    with pytest.raises(ValueError, match="^configs"):
        ttq.configuration("bogus")


FAULTS = """
import resource, sys
import numpy as np
from benchmarks import numpy_reference as ref
print(ref.heap_temporaries() if sys.argv[1] == "heap" else None)
x = np.ones(1 << 17)  # 1 MiB of float64: each temporary of x * 2 is as large
(x * 2.0).sum()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    (x * 2.0).sum()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(sys.platform != "linux", reason="glibc's mallopt")
def test_heap_temporaries_stops_numpy_faulting_its_temporaries_in():
    """In a process whose malloc maps every large block fresh (here forced with
    MALLOC_MMAP_THRESHOLD_; the state the benchmarks' NumPy baselines were found in), a 1 MiB
    temporary faults its 256 pages in on every operation; after ``heap_temporaries()`` it comes
    from the heap and is reused."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536", PYTHONPATH=root)

    def faults(mode):
        out = subprocess.run([sys.executable, "-c", FAULTS, mode], env=env, capture_output=True, text=True,
                             cwd=root, timeout=120)
        assert out.returncode == 0, out.stderr[-2000:]
        flag, n = out.stdout.split()
        return flag, int(n)

    assert faults("plain")[1] > 50 * 200  # ~257 faults an operation
    flag, n = faults("heap")
    assert flag == "True" and n < 500


def test_train_throughput_interleaves_two_presets():
    """benchmarks.train_throughput --against: both presets' compiled chunks timed alternately in
    one process; the ratio is per update against the first preset (1 for itself)."""
    from benchmarks.train_throughput import interleaved
    from dpdjax.config import PRESETS
    r = interleaved(["test", "quick"], updates=2, rounds=2)
    assert [row["preset"] for row in r["rows"]] == ["test", "quick"] and r["rounds"] == 2
    first, second = r["rows"]
    assert first["ratio"] == 1.0 and second["ratio"] > 0
    assert np.isclose(second["ratio"], first["s_per_update"] / second["s_per_update"])
    for row in r["rows"]:
        config = PRESETS[row["preset"]].config
        assert row["n_envs"] == config.n_envs
        assert np.isclose(row["env_steps_per_s"], config.env_steps_per_update / row["s_per_update"])


def test_time_to_quality_pipelined_successor(tmp_path):
    """paper_fast_pipelined is paper_fast with pipelined updates; it runs alone in its process
    (python -m asks for two host devices: pipeline_devices 2) and in-process here on one device."""
    import dataclasses

    from benchmarks import time_to_quality as ttq
    from dpdjax.config import PRESETS
    from dpdjax.errors import UsageError
    fast, piped = PRESETS["paper_fast"], PRESETS["paper_fast_pipelined"]
    assert piped.config == dataclasses.replace(fast.config, pipeline=True, n_updates=piped.config.n_updates)
    assert piped.hparams == fast.hparams
    assert ttq.configuration(ttq.PIPELINED) == (piped.config, piped.hparams)
    quick, _ = ttq.configuration(ttq.PIPELINED, "test")
    assert quick == dataclasses.replace(ttq.configuration("paper_fast", "test")[0], pipeline=True)
    with pytest.raises(UsageError, match="--configs"):
        ttq.main(["--quick", "--configs", "paper_fast", ttq.PIPELINED, "--out", str(tmp_path)])
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = tmp_path / "two"
    proc = subprocess.run([sys.executable, "-m", "benchmarks.time_to_quality", "--quick", "--configs", ttq.PIPELINED,
                           "--out", str(out)], cwd=root, capture_output=True, text=True, timeout=900,
                          env=dict(os.environ, PYTHONPATH=root))
    assert proc.returncode == 0, proc.stderr[-3000:]
    two = json.loads((out / "time_to_quality.json").read_text())["runs"][0]
    assert ttq.main(["--quick", "--configs", ttq.PIPELINED, "--out", str(tmp_path / "one")]) == 0
    one = json.loads((tmp_path / "one" / "time_to_quality.json").read_text())["runs"][0]
    assert (two["pipeline_devices"], one["pipeline_devices"]) == (2, 1)
    for a, b in zip(two["points"], one["points"]):  # the same algorithm on one or two devices
        np.testing.assert_allclose(a["training_final_bound_m"], b["training_final_bound_m"], rtol=1e-4)
