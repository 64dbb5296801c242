"""Geometry baselines: the gradient optimiser reaches the analytic free-space optimum."""

import jax
import numpy as np
import pytest

from dpdjax.baselines import (analytic_optimum_bound, bound_of, circle_geometry, optimize_ga,
                              optimize_geometry, optimize_pso)
from dpdjax.baselines.command import main
from dpdjax.physics import World


@pytest.mark.parametrize("L", [3, 4])
def test_gradient_reaches_the_analytic_optimum(L):
    world = World.free_space()
    res = optimize_geometry(world, jax.random.PRNGKey(0), n_stations=L, n_starts=32, steps=400)
    opt = float(analytic_optimum_bound(world, L))
    assert float(res.bound) <= opt * 1.01, (float(res.bound), opt)
    assert float(res.bound) >= opt * (1 - 1e-4)  # nothing beats the optimum
    r = np.linalg.norm(np.asarray(res.stations - world.emitter), axis=-1)
    np.testing.assert_allclose(r, world.forbidden_radius, rtol=1e-3)
    ang = np.arctan2(*np.asarray(res.stations).T[::-1])
    assert abs(np.exp(2j * ang).sum()) < 0.05  # balanced angles (Bishop et al. 2010)
    assert np.all(np.asarray(world.feasible(res.stations)))


def test_analytic_optimum_matches_the_circle():
    world = World.free_space()
    for L in (3, 4, 5):
        circ = circle_geometry(world, n_stations=L, radius=world.forbidden_radius)
        np.testing.assert_allclose(circ.bound, analytic_optimum_bound(world, L), rtol=1e-4)


def test_oracle_beats_empirical_evolution_on_the_true_world():
    world = World.default()
    emp = world.empirical()
    oracle = optimize_geometry(world, jax.random.PRNGKey(0), n_stations=3)
    for fn in (optimize_ga, optimize_pso):
        res = fn(emp, jax.random.PRNGKey(1), n_stations=3, generations=150)
        assert np.all(np.asarray(world.feasible(res.stations)))
        # on the empirical model they find its optimum ...
        assert float(res.bound) <= float(analytic_optimum_bound(emp, 3)) * 1.02
        # ... which is worse than the oracle on the true world
        assert float(bound_of(world, res.stations)) > float(oracle.bound)


def test_cli_writes_table_json_and_png(tmp_path, capsys):
    assert main(["--stations", "3", "--out", str(tmp_path), "--n-starts", "8", "--generations", "40"]) == 0
    out = capsys.readouterr().out
    assert "PSO (empirical)" in out and "gradient (true world, oracle)" in out
    assert (tmp_path / "baselines.json").exists() and (tmp_path / "baselines.png").stat().st_size > 10_000


def test_cli_bad_input_exits_2(tmp_path, capsys):
    assert main(["--stations", "1", "--out", str(tmp_path)]) == 2
    assert "stations" in capsys.readouterr().err
