"""Shared fixtures: float64 where a test checks physics to reference precision."""

import jax
import jax.numpy as jnp
import pytest

from dpdjax.physics import centred_freqs, make_scenario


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
