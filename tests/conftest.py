"""Shared fixtures: float64 where a test checks physics to reference precision.

No persistent compilation cache by default: writing a compiled program to JAX's persistent
cache (``executable.serialize()`` in ``jax._src.compilation_cache.put_executable_and_time``)
crashed a test worker with a segmentation fault on fresh clones of this suite (seen twice; the
faulthandler dump ends in that call), a native fault in XLA's CPU runtime. ``DPDJAX_TEST_CACHE=1``
turns the cache back on (``.jax_cache/`` at the repository root, or ``$JAX_COMPILATION_CACHE_DIR``),
shared by the test workers and the subprocesses they start (training CLI runs, notebooks): a
warm cache makes a second run of the suite much faster.
"""

import os

if os.environ.get("DPDJAX_TEST_CACHE") == "1":
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                          os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache"))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
# Tests compile many small programs once each: LLVM's optimisation passes cost more than they save
# here (inherited by the subprocesses the tests start). The last bits of results can differ
# from the default level, so every test compares runs made under these same flags.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import pytest  # noqa: E402

from dpdjax.physics import centred_freqs, make_scenario  # noqa: E402


@pytest.fixture
def x64():
    """Run the test body with 64-bit JAX types (restored afterwards)."""
    with jax.enable_x64(True):
        yield


def random_scene(key, *, L=None, M=None, J=None, K=None, span=4000.0, freq_offset=0.0):
    """A random scene with non-constant-modulus waveform, random gains, axes and noise."""
    ks = jax.random.split(key, 12)
    L = int(jax.random.randint(ks[0], (), 2, 6)) if L is None else L
    M = int(jax.random.randint(ks[1], (), 2, 7)) if M is None else M
    J = int(jax.random.randint(ks[2], (), 4, 33)) if J is None else J
    K = int(jax.random.randint(ks[3], (), 1, 9)) if K is None else K
    stations = jax.random.uniform(ks[4], (L, 2), minval=-span, maxval=span)
    emitter = jax.random.uniform(ks[5], (2,), minval=-span / 4, maxval=span / 4)
    wf = (0.3 + jax.random.uniform(ks[6], (J, K))) * jnp.exp(2j * jnp.pi * jax.random.uniform(ks[7], (J, K)))
    gains = (0.2 + jax.random.uniform(ks[8], (L,))) * jnp.exp(2j * jnp.pi * jax.random.uniform(ks[9], (L,)))
    angles = jax.random.uniform(ks[10], (L,), minval=-jnp.pi, maxval=jnp.pi)
    noise = 0.5 + jax.random.uniform(ks[11], (L,)) * 2
    return make_scenario(stations=stations, emitter=emitter, array_angles=angles,
                         freqs=centred_freqs(J) + freq_offset, waveform=wf, gains=gains,
                         noise_var=noise, n_elements=M)


# The longest files first (their cold-cache durations, 2 workers, 2026-12-17, session 8): pytest-xdist
# (--dist loadfile) hands out whole files in collection order, so a long file collected last
# would leave the other workers idle at the end.
LONGEST_FIRST = ("test_train.py", "test_reliability.py", "test_experiments.py", "test_multi_emitter.py",
                 "test_env.py", "test_fast_kernels.py", "test_notebooks.py", "test_system_training.py",
                 "test_generalist.py", "test_generalization.py", "test_several_emitters.py",
                 "test_env_systems.py", "test_systems.py", "test_integrations.py", "test_sharding.py",
                 "test_benchmarks.py", "test_dpd_vs_two_step.py", "test_properties.py", "test_estimator.py",
                 "test_baselines.py", "test_crlb.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(os.path.basename(str(item.fspath)), len(rank)))  # stable: order within a file kept
