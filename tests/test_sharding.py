"""Episodes sharded over devices (jax.sharding) reproduce the single-device run.

The multi-device cases run in a subprocess with XLA_FLAGS=--xla_force_host_platform_device_count=N
(the flag must be set before JAX starts)."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from dpdjax.sharding import check_divisible, episode_mesh, mesh_size, shard_episodes
from dpdjax.config import PRESETS
from dpdjax.train import make_components

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    from dpdjax.sharding import episode_mesh
    from test_sharding import tiny_run  # tests/ is on PYTHONPATH

    n = int(sys.argv[1])
    assert jax.device_count() == n, jax.device_count()
    print(json.dumps(tiny_run(episode_mesh(n), with_eval=n == 4)))
""")


def tiny_run(mesh, with_eval=True):
    """Two updates (and an evaluation) of a tiny config; a JSON-able digest of the results."""
    import numpy as np

    from dpdjax.env import EnvConfig
    from dpdjax.sharding import replicate
    from dpdjax.config import HParams, TrainConfig
    from dpdjax.evaluation import evaluate
    from dpdjax.train import init_runner, make_chunk

    cfg = TrainConfig(env=EnvConfig(t_max=4), n_envs=16, n_updates=2, n_epochs=1, n_minibatches=2,
                      hidden=8, message_dim=2, chunk_updates=2, eval_episodes=16)
    runner = replicate(init_runner(make_components(cfg, mesh), jax.random.PRNGKey(3), HParams()), mesh)
    runner, metrics = make_chunk(cfg, 2, mesh)(runner, HParams())
    out = dict(metrics={k: np.asarray(v).tolist() for k, v in metrics.items()},
               params=[float(np.abs(np.asarray(x)).sum()) for x in jax.tree.leaves(runner.params)],
               shards=len(jax.tree.leaves(runner.params)[0].sharding.device_set))
    if with_eval:
        greedy, rand = evaluate(cfg, runner.params, mesh=mesh)
        out.update(eval_bounds=np.asarray(greedy.bounds[-1]).tolist(),
                   random_bounds=np.asarray(rand.bounds[-1]).tolist(),
                   eval_shards=len(greedy.bounds.sharding.device_set))
    return out


def test_sharded_runs_match_single_device():
    """4 CPU devices (a subprocess, run concurrently) against this process's 1 device: the
    training chunk and the evaluation rollout. Other device counts: DPDJAX_TEST_DEVICES="2,4"
    (one multi-device case by default keeps the suite short)."""
    procs = {}
    counts = [int(n) for n in os.environ.get("DPDJAX_TEST_DEVICES", "4").split(",")]
    for n in counts:
        # Keep this process's XLA flags (the suite's optimisation level, conftest.py) and add the
        # device count: replacing them would compile the subprocess at full optimisation.
        flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={n}".strip()
        env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu",
                   PYTHONPATH=os.pathsep.join([os.path.dirname(os.path.abspath(__file__)),
                                               os.environ.get("PYTHONPATH", "")]))
        procs[n] = subprocess.Popen([sys.executable, "-c", SCRIPT, str(n)], env=env,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    one = tiny_run(None)
    assert one["shards"] == 1 and one["eval_shards"] == 1
    for n, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=600)
        assert proc.returncode == 0, stderr[-3000:]
        sharded = json.loads(stdout.strip().splitlines()[-1])
        assert sharded["shards"] == n  # parameters replicated over the n devices
        for k, v in one["metrics"].items():  # same seed, same metrics (up to the order of float sums)
            np.testing.assert_allclose(sharded["metrics"][k], v, rtol=1e-4, atol=1e-5, err_msg=f"{n}: {k}")
        np.testing.assert_allclose(sharded["params"], one["params"], rtol=1e-4, err_msg=str(n))
        if n == 4:
            assert sharded["eval_shards"] == n  # episodes split over the devices
            np.testing.assert_allclose(sharded["eval_bounds"], one["eval_bounds"], rtol=1e-4)
            np.testing.assert_allclose(sharded["random_bounds"], one["random_bounds"], rtol=1e-5)


def test_mesh_helpers_on_one_device():
    mesh = episode_mesh()
    assert mesh_size(mesh) == jax.device_count() and mesh_size(None) == 1
    x = jax.numpy.ones((4, 3))
    assert shard_episodes(x, None) is x
    with pytest.raises(ValueError, match="n_devices"):
        episode_mesh(jax.device_count() + 1)


def test_indivisible_episodes_name_the_field():
    class FakeMesh:  # only .shape is read
        shape = {"episodes": 3}
    with pytest.raises(ValueError, match="n_envs: 16 episodes do not split evenly over 3 devices"):
        check_divisible(16, FakeMesh(), "n_envs")
    with pytest.raises(ValueError, match="n_envs"):
        make_components(PRESETS["test"].config, FakeMesh())
