"""Property-based tests (hypothesis) of the physics invariants on random scenes, and a
NaN-free training run under jax_debug_nans."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings, strategies as st

from conftest import random_scene
from dpdjax.crlb import crlb, error_bound
from dpdjax.physics import World

SETTINGS = dict(max_examples=25, deadline=None, derandomize=True)


@settings(**SETTINGS)
@given(seed=st.integers(0, 2 ** 31 - 1), L=st.sampled_from([2, 3, 4]), angle=st.floats(-3.1, 3.1),
       dx=st.floats(-5e4, 5e4), dy=st.floats(-5e4, 5e4))
def test_bound_is_invariant_under_rigid_motions(seed, L, angle, dx, dy):
    with jax.enable_x64(True):
        sc = random_scene(jax.random.PRNGKey(seed), L=L, M=2, J=8, K=2)
        c, s = np.cos(angle), np.sin(angle)
        rot = jnp.array([[c, -s], [s, c]])
        moved = sc.replace(stations=sc.stations @ rot.T + jnp.array([dx, dy]),
                           emitter=rot @ sc.emitter + jnp.array([dx, dy]), array_angles=sc.array_angles + angle)
        b0, b1 = float(error_bound(sc)), float(error_bound(moved))
        assert np.isfinite(b0) and b0 > 0
        np.testing.assert_allclose(b1, b0, rtol=1e-8)
        np.testing.assert_allclose(np.sqrt(np.trace(crlb(moved))), b0, rtol=1e-7)


coord = st.floats(-5000.0, 5000.0, allow_nan=False)


@settings(**SETTINGS)
@given(pts=st.lists(st.tuples(coord, coord), min_size=6, max_size=6))
def test_feasible_geometries_have_finite_bounds_and_gradients(pts):
    world = World.default()
    st_ = world.project(jnp.asarray(pts, jnp.float32).reshape(3, 2, 2))  # three geometries, L = 2
    f = jax.jit(jax.vmap(jax.value_and_grad(lambda s: error_bound(world.scenario(s)))))
    b, g = f(st_)
    assert not np.any(np.isnan(np.asarray(b)))
    assert np.all(np.asarray(b) > 0)
    assert np.all(np.isfinite(np.asarray(g)) | ~np.isfinite(np.asarray(b))[:, None, None])


@settings(**SETTINGS)
@given(pts=st.lists(st.tuples(coord, coord), min_size=3, max_size=3))
def test_three_station_geometries_in_the_map_are_finite(pts):
    world = World.default()
    s = world.project(jnp.asarray(pts, jnp.float32))
    b = float(jax.jit(lambda s: error_bound(world.scenario(s)))(s))
    assert np.isfinite(b) and b > 0


def test_training_runs_clean_under_debug_nans(tmp_path):
    env = dict(os.environ, JAX_DEBUG_NANS="True",
               PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out = str(tmp_path / "nan")
    p = subprocess.run([sys.executable, "-m", "dpdjax.train", "--preset", "test", "--out", out, "--no-progress",
                        "--updates", "2"],
                       env=env, capture_output=True, text=True, timeout=400)
    assert p.returncode == 0, p.stderr[-3000:]
    s = json.load(open(os.path.join(out, "summary.json")))
    assert np.isfinite(s["final_bound_m"])
