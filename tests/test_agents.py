"""Agents: VDN mixing, eq. 25, TD(lambda), the IB KL, GRU resets."""

import jax
import jax.numpy as jnp
import numpy as np

from dpdjax.agents import (RecurrentHead, counterfactual_advantage, gaussian_kl, lambda_returns,
                           message_size, policy_loss, vdn_mix)


def test_vdn_is_the_sum_and_ignores_agent_order():
    q = jax.random.normal(jax.random.PRNGKey(0), (7, 5))
    np.testing.assert_allclose(vdn_mix(q), q.sum(-1), rtol=1e-6)
    perm = jnp.array([3, 0, 4, 1, 2])
    np.testing.assert_allclose(vdn_mix(q[:, perm]), vdn_mix(q), rtol=1e-6)


def test_eq25_advantage_hand_checked():
    q = jnp.array([1.0, 2.0, 3.0])
    pi = jnp.array([0.2, 0.3, 0.5])
    # A = Q(a) - sum_a' pi(a') Q(a') = 3 - (0.2 + 0.6 + 1.5) = 0.7
    np.testing.assert_allclose(counterfactual_advantage(q, pi, jnp.array(2)), 0.7, rtol=1e-6)
    np.testing.assert_allclose(counterfactual_advantage(q, pi, jnp.array(0)), -1.3, rtol=1e-6)
    # the policy-weighted mean of the advantage is zero
    advs = jnp.stack([counterfactual_advantage(q, pi, jnp.array(a)) for a in range(3)])
    np.testing.assert_allclose(jnp.sum(pi * advs), 0.0, atol=1e-6)


def test_lambda_returns_limits():
    r = jnp.array([1.0, 2.0, 3.0, 4.0])
    d = jnp.array([0.0, 0.0, 0.0, 1.0])
    v_next = jnp.array([10.0, 20.0, 30.0, 99.0])  # the last is past a terminal: unused
    g1 = lambda_returns(r, d, v_next, gamma=0.5, lam=1.0)
    np.testing.assert_allclose(g1, [1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 4, 2 + 0.5 * 3 + 0.25 * 4, 3 + 0.5 * 4, 4])
    g0 = lambda_returns(r, d, v_next, gamma=0.5, lam=0.0)
    np.testing.assert_allclose(g0, [1 + 5, 2 + 10, 3 + 15, 4])


def test_kl_is_zero_iff_posterior_equals_prior():
    s = 0.7
    enc = jnp.concatenate([jnp.zeros(4), jnp.full(4, jnp.log(s))])
    np.testing.assert_allclose(gaussian_kl(enc, s), 0.0, atol=1e-6)
    enc2 = jnp.concatenate([jnp.array([0.5, 0.0, 0.0, 0.0]), jnp.full(4, jnp.log(s))])
    kl = gaussian_kl(enc2, s)
    np.testing.assert_allclose(kl[0], 0.5 ** 2 / (2 * s ** 2), rtol=1e-5)
    assert float(kl[1]) < 1e-6
    sizes = message_size(jnp.array([[0.5, 0.0, 0.2, 0.01]]))
    assert int(sizes.active_dims) == 2
    np.testing.assert_allclose(sizes.bits, 0.71 / np.log(2), rtol=1e-5)


def test_gru_resets_on_the_first_flag_at_the_right_step():
    net = RecurrentHead(hidden=8, out=3)
    x = jax.random.normal(jax.random.PRNGKey(0), (10, 2, 5))
    first = jnp.zeros((10, 2), bool).at[0].set(True).at[6, 0].set(True)  # env 0 restarts at t = 6
    params = net.init(jax.random.PRNGKey(1), jnp.zeros((2, 8)), x[0], first[0])

    def run(xs, fs):
        def body(h, inp):
            h, y = net.apply(params, h, *inp)
            return h, y
        return jax.lax.scan(body, jnp.full((2, 8), 0.3), (xs, fs))[1]

    y = run(x, first)
    fresh = run(x[6:], jnp.ones((4, 2), bool).at[1:].set(False))
    np.testing.assert_allclose(y[6:, 0], fresh[:, 0], rtol=1e-6)  # env 0: as if it started at t = 6
    assert not np.allclose(y[6:, 1], fresh[:, 1])  # env 1 did not reset
    assert not np.allclose(y[5, 0], run(x[5:], jnp.ones((5, 2), bool))[0, 0])  # not one step early


def test_policy_loss_is_the_policy_gradient_on_fresh_data():
    logits = jax.random.normal(jax.random.PRNGKey(0), (6, 4))
    a = jnp.array([0, 1, 2, 3, 0, 1])
    adv = jax.random.normal(jax.random.PRNGKey(1), (6,))
    old = jnp.take_along_axis(jax.nn.log_softmax(logits), a[:, None], -1)[:, 0]
    g = jax.grad(lambda l: policy_loss(l, a, old, adv, clip_eps=0.2, ent_coef=0.0)[0])(logits)
    g_pg = jax.grad(lambda l: -jnp.mean(jnp.take_along_axis(jax.nn.log_softmax(l), a[:, None], -1)[:, 0] * adv))(logits)
    np.testing.assert_allclose(g, g_pg, rtol=1e-5, atol=1e-7)
