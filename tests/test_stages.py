"""Pipelined updates (TrainConfig.pipeline, dpdjax.stages): each update learns from the previous
update's rollout; on two devices the halves run side by side and give the one-device results.

The two-device case runs in a subprocess with two XLA host devices (set before JAX starts)."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from dpdjax.config import PRESETS, HParams, Preset, TrainConfig
from dpdjax.env import EnvConfig
from dpdjax.errors import UsageError
from dpdjax.evaluation import heldout_worlds
from dpdjax.stages import chunk_for, on_first_device, pipeline_devices, request_for_argv, stage_mesh, stages_for
from dpdjax.train import init_runner, make_chunk, make_components, rollout
from dpdjax.training_run import train_run
from experiments import generalist_curves

TINY = TrainConfig(env=EnvConfig(t_max=4), n_envs=16, n_updates=4, n_epochs=1, n_minibatches=2, hidden=8,
                   message_dim=2, chunk_updates=2, eval_episodes=16, pipeline=True, param_average=0.9)

SCRIPT = textwrap.dedent("""
    import json
    import jax
    jax.config.update("jax_num_cpu_devices", 2)
    import numpy as np
    from dpdjax.config import HParams
    from dpdjax.sharding import replicate
    from dpdjax.stages import chunk_for, on_first_device, pipeline_devices, stages_for
    from dpdjax.train import init_runner, make_components
    from test_stages import TINY

    assert jax.device_count() == 2, jax.device_count()
    mesh = stages_for(TINY)
    runner = replicate(init_runner(make_components(TINY), jax.random.PRNGKey(3), HParams()), mesh)
    runner, metrics = chunk_for(TINY, 3, mesh)(runner, HParams())
    first = on_first_device(runner.params, mesh)
    print(json.dumps(dict(metrics={k: np.asarray(v).tolist() for k, v in metrics.items()},
                          params=[np.asarray(x).ravel().tolist() for x in jax.tree.leaves(runner.params)],
                          pending=np.asarray(runner.pending.bounds).ravel().tolist(),
                          devices=len(jax.tree.leaves(runner.params)[0].sharding.device_set),
                          first=[str(d) for d in jax.tree.leaves(first)[0].sharding.device_set],
                          recorded=pipeline_devices(TINY, mesh))))
""")


def test_each_update_learns_from_the_rollout_before_it():
    """Update 0 learns from the rollout collected at initialisation; update u keeps the rollout
    of the parameters it started from for update u + 1. Without ``pipeline`` no rollout is kept."""
    parts = make_components(TINY)
    r0 = init_runner(parts, jax.random.PRNGKey(3), HParams())
    r1, m1 = make_chunk(TINY, 1)(r0, HParams())
    np.testing.assert_allclose(m1["final_bound"][0], np.mean(np.asarray(r0.pending.bounds[-1])), rtol=1e-6)
    _, k_roll, _ = jax.random.split(r0.key, 3)
    own = jax.jit(lambda p, k: rollout(parts, p, k, n_envs=TINY.n_envs))(r0.params, k_roll)
    np.testing.assert_allclose(np.asarray(r1.pending.bounds), np.asarray(own.bounds), rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(r1.pending.actions), np.asarray(own.actions))
    r2, m2 = make_chunk(TINY, 1)(r1, HParams())
    np.testing.assert_allclose(m2["final_bound"][0], np.mean(np.asarray(own.bounds[-1])), rtol=1e-6)
    plain = dataclasses.replace(TINY, pipeline=False)
    assert init_runner(make_components(plain), jax.random.PRNGKey(3), HParams()).pending is None


def test_two_devices_give_the_one_device_results():
    """Three updates with the halves on two host devices (a subprocess) against this process's
    one device, the same config and seed: metrics and parameters equal to float32 rounding."""
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([os.path.dirname(os.path.abspath(__file__)), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    runner, metrics = make_chunk(TINY, 3)(init_runner(make_components(TINY), jax.random.PRNGKey(3), HParams()),
                                          HParams())
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-3000:]
    staged = json.loads(stdout.strip().splitlines()[-1])
    assert staged["devices"] == 2 and staged["recorded"] == 2  # the runner is on both stages
    assert staged["first"] == ["cpu:0"]  # evaluation's copy is on device 0 alone
    for k, v in metrics.items():
        np.testing.assert_allclose(staged["metrics"][k], np.asarray(v), rtol=1e-4, atol=1e-5, err_msg=k)
    for got, want in zip(staged["params"], jax.tree.leaves(runner.params)):
        np.testing.assert_allclose(got, np.asarray(want).ravel(), rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(staged["pending"], np.asarray(runner.pending.bounds).ravel(), rtol=1e-4)


def test_a_resumed_pipelined_run_matches_the_uninterrupted_one(tmp_path):
    """The kept rollout is part of the checkpoint: resuming from update 2 of 4 ends with the
    uninterrupted run's parameters, bit for bit (one device, the same program)."""
    full, cut = str(tmp_path / "full"), str(tmp_path / "cut")
    a = train_run(full, TINY, HParams(), preset="test", seed=5, progress=False)
    assert a["pipeline_devices"] == 1  # this process has one device: the halves one after the other
    shutil.copytree(full, cut)
    shutil.rmtree(os.path.join(cut, "checkpoints", "4"))
    os.remove(os.path.join(cut, "summary.json"))
    b = train_run(cut, TINY, HParams(), preset="test", seed=5, progress=False, resume=True)
    assert b["params_digest"] == a["params_digest"] and b["final_bound_m"] == a["final_bound_m"]


def test_a_pipelined_config_splits_no_episodes(tmp_path):
    with pytest.raises(UsageError, match="--devices"):
        train_run(str(tmp_path / "run"), TINY, HParams(), preset="test", seed=0, progress=False, n_devices=2)


def test_one_device_trains_a_pipelined_config_in_the_one_device_program():
    """Here (one device) no stages are made: the chunk is dpdjax.train's, the policy stays put,
    and the run records one pipeline device (0 for a config without the pipeline)."""
    assert jax.device_count() == 1
    plain = dataclasses.replace(TINY, pipeline=False)
    assert stages_for(TINY) is None and stages_for(plain) is None
    assert (pipeline_devices(TINY, None), pipeline_devices(plain, None)) == (1, 0)
    runner = init_runner(make_components(TINY), jax.random.PRNGKey(3), HParams())
    assert on_first_device(runner.params, None) is runner.params
    a, _ = chunk_for(TINY, 1, None)(runner, HParams())
    b, _ = make_chunk(TINY, 1)(runner, HParams())
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_stages_need_two_devices_and_the_command_line_asks_for_them():
    jax.devices()  # the backends are up: nothing below can change this process's devices
    with pytest.raises(ValueError, match="pipeline"):
        stage_mesh(jax.devices()[:1])
    assert PRESETS["general"].config.pipeline and not PRESETS["general_long_final"].config.pipeline
    assert not request_for_argv(["--preset", "general_long_final", "--out", "x"])  # not pipelined: nothing asked
    assert not request_for_argv(["--out", "x"])
    assert not request_for_argv(["--preset", "general"], flag="--training")  # another flag's preset
    # Here the backends are up with one device: asking changes nothing and says so.
    assert request_for_argv(["--preset=general_pipelined"]) is (len(jax.devices("cpu")) >= 2)


CURVE_SCRIPT = textwrap.dedent("""
    import jax
    jax.config.update("jax_num_cpu_devices", 2)
    import json
    from test_stages import curve_of_tiny
    print(json.dumps(curve_of_tiny()))
""")


def curve_of_tiny() -> dict:
    """experiments.generalist_curves' training of a tiny pipelined preset on random maps, four
    updates scored on 8 held-out maps after the last: its devices, training metric and ratios."""
    config = dataclasses.replace(TINY, random_worlds=True, random_emitter=True)
    PRESETS["tiny_pipelined_maps"] = Preset("tiny_pipelined_maps", config, HParams())
    maps = heldout_worlds(8, **config.map_kwargs)
    ones = np.ones(8)
    c = generalist_curves.curve("tiny_pipelined_maps", 0, 8, 4, maps, jax.random.PRNGKey(1), ones, ones,
                                np.asarray(maps.emitter), updates=4)
    point = c["points"][-1]
    return dict(devices=c["pipeline_devices"], update=point["update"], train_final=point["train_final_bound_m"],
                bounds=point["average"]["ratios"])


def test_generalist_curves_trains_a_pipelined_preset_on_two_devices():
    """experiments.generalist_curves trains a pipelined preset on the two stages when there are
    two devices (a subprocess) and on one here, to the same training metric."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join(
        [os.path.dirname(os.path.abspath(__file__)), root, os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-c", CURVE_SCRIPT], env=env, cwd=root, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        here = curve_of_tiny()
    finally:
        PRESETS.pop("tiny_pipelined_maps", None)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-3000:]
    staged = json.loads(stdout.strip().splitlines()[-1])
    assert (staged["devices"], here["devices"]) == (2, 1) and staged["update"] == here["update"] == 4
    np.testing.assert_allclose(staged["train_final"], here["train_final"], rtol=1e-4)
    np.testing.assert_allclose(np.mean(staged["bounds"]), np.mean(here["bounds"]), rtol=1e-2)
