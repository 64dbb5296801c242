"""The jitted VDN / information-bottleneck actor-critic trainer (paper Algorithm 1).

``make_train(config)`` returns a pure ``train(key, hparams)``: a ``lax.scan`` over updates,
each a vmapped rollout of ``n_envs`` episodes (a ``lax.scan`` over ``t_max`` steps) followed
by ``n_epochs`` x ``n_minibatches`` gradient steps (:func:`gradient_step`) on

    L = L_actor + vf_coef (L_TD + lambda L_IB)                          (eqs. 20, 23, 24-26)

It is jittable and vmappable over seeds and over the traced :class:`~dpdjax.config.HParams`.
``make_chunk`` runs the same scan for a fixed number of updates, jitted, so that a run can be
checkpointed between chunks (:mod:`dpdjax.training_run`). The command line is
``python -m dpdjax.train`` (:mod:`dpdjax.cli`).

Each update's rollout starts fresh episodes (``t_max`` steps, all environments in step), so a
rollout is exactly one episode per environment. The learner's design and its departures from
the paper are in docs/design.md (sections 7 and 8).
"""

if __name__ == "__main__":  # python -m dpdjax.train: run the CLI on the package's module, not this copy
    import sys

    from dpdjax.stages import request_for_argv
    request_for_argv(sys.argv[1:])  # a pipelined preset's two host devices, before JAX starts
    from dpdjax.cli import train_main
    sys.exit(train_main())

from typing import Any, Callable, Dict, NamedTuple, Tuple

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.sharding import Mesh

from dpdjax import privileged
from dpdjax.agents.losses import counterfactual_advantage, lambda_returns, policy_loss, td_loss
from dpdjax.agents.messaging import gaussian_kl, message_size, sample_message
from dpdjax.agents.mixer import vdn_mix
from dpdjax.agents.networks import AgentNetworks, make_networks
from dpdjax.config import HParams, TrainConfig
from dpdjax.env import EnvParams, LocationEnv, Observation
from dpdjax.physics import World
from dpdjax.sharding import check_divisible, shard_episodes

Array = jax.Array


# ---------------------------------------------------------------------------------------
# STATE
# ---------------------------------------------------------------------------------------
@struct.dataclass
class Carry:
    """Recurrent state of all networks: actor/critic [N, L, H], encoder [N, H]."""

    actor: Array
    critic: Array
    encoder: Array


@struct.dataclass
class Trajectory:
    """One rollout, time-major [T, N, ...]."""

    obs: Observation
    first: Array  # [T, N] bool: obs is the first of an episode (reset the GRUs)
    eps: Array  # [T, N, d] message noise
    actions: Array  # [T, N, L] int32
    log_probs: Array  # [T, N, L]
    rewards: Array  # [T, N]
    dones: Array  # [T, N] bool
    bounds: Array  # [T, N] m, after each step
    prev_bounds: Array  # [T, N] m, before each step
    in_low_snr: Array  # [T, N, L] bool
    stations: Array  # [T, N, L, 2] m, after each step
    truth: Array | None = None  # [T, N, L, F] the critic's truth features of obs's state
    # (``TrainConfig.critic_truth``; :func:`dpdjax.privileged.critic_truth`), else None


@struct.dataclass
class RunnerState:
    """Everything a chunk of training carries (and a checkpoint stores).

    ``average``: the moving average of ``params`` (``TrainConfig.param_average`` > 0), else
    None. :attr:`policy` is what evaluations deploy. ``pending``: with ``TrainConfig.pipeline``,
    the rollout the next update learns from (collected with ``params`` as they were before the
    last update; at initialisation with the initial parameters), else None."""

    params: Any
    opt_state: Any
    key: Array
    update: Array  # [] int32, updates done
    average: Any = None
    pending: Any = None  # Trajectory | None

    @property
    def policy(self):
        """The parameters to evaluate: the moving average where one is kept, else ``params``."""
        return self.params if self.average is None else self.average


class Components(NamedTuple):
    """The static pieces a config assembles (no arrays, nothing learned): the config, the
    environment, the network modules and the device mesh. ``mesh``: split episodes over these
    devices (:mod:`dpdjax.sharding`); None runs on the default device."""

    config: TrainConfig
    env: LocationEnv
    nets: AgentNetworks
    mesh: Mesh | None = None


def make_components(config: TrainConfig, mesh: Mesh | None = None) -> Components:
    """Assemble the environment and networks of ``config`` (checks that ``mesh`` divides the batches)."""
    check_divisible(config.n_envs, mesh, "n_envs")
    check_divisible(config.n_envs // config.n_minibatches, mesh, "n_minibatches")
    check_divisible(config.eval_episodes, mesh, "eval_episodes")
    env = LocationEnv(config.env)
    actor_bias = ((0.0,) * config.env.n_moves + (float(config.rule_prior),)) if config.rule_prior else ()
    nets = make_networks(n_actions=config.env.n_actions, hidden=config.hidden, message_dim=config.message_dim,
                         dueling=config.dueling, actor_bias=actor_bias)
    return Components(config=config, env=env, nets=nets, mesh=mesh)


def make_optimizer(hp: HParams, lr_scale: Array | float = 1.0) -> optax.GradientTransformation:
    """Global-norm clip then Adam at ``hp.lr * lr_scale`` (the scale of :func:`lr_factor`; the
    optimiser's state does not depend on it)."""
    return optax.chain(optax.clip_by_global_norm(hp.max_grad_norm), optax.adam(hp.lr * lr_scale, eps=1e-5))


def decay_factor(start_fraction: float, n_updates: int, update: Array) -> Array | float:
    """A linear decay's multiplier at the update with 0-based index ``update``: 1 up to
    ``start_fraction * n_updates``, then linear, reaching 1 / (n_updates - start) at the last
    update (0 beyond it); the Python float 1.0 when ``start_fraction >= 1`` (no decay)."""
    if start_fraction >= 1.0:
        return 1.0
    start = start_fraction * n_updates
    return jnp.clip((n_updates - update) / (n_updates - start), 0.0, 1.0)


def lr_factor(config: TrainConfig, update: Array) -> Array | float:
    """The learning rate's multiplier (``TrainConfig.lr_decay_start``; :func:`decay_factor`)."""
    return decay_factor(config.lr_decay_start, config.n_updates, update)


def ent_factor(config: TrainConfig, update: Array) -> Array | float:
    """The entropy bonus's multiplier (``TrainConfig.ent_decay_start``; :func:`decay_factor`)."""
    return decay_factor(config.ent_decay_start, config.n_updates, update)


# ---------------------------------------------------------------------------------------
# NETWORK PLUMBING
# ---------------------------------------------------------------------------------------
def station_ids(config: TrainConfig) -> Array:
    """The id part of each station's input.  [L, L]: one-hot rows, or (``vice_ids=False``)
    the central station's one-hot row and zero rows for the vice stations."""
    L, c = config.env.n_stations, config.env.central
    eye = jnp.eye(L)
    return eye if config.vice_ids else eye * (jnp.arange(L) == c)[:, None]


def agent_inputs(parts: Components, obs: Observation, message: Array) -> Array:
    """Per-station network input [N, L, D]: own features, station id, message (vice stations),
    the central station's full view (central station only)."""
    cfg = parts.config
    L, c = cfg.env.n_stations, cfg.env.central
    n = obs.agents.shape[0]
    is_central = (jnp.arange(L) == c)[None, :, None]
    ids = jnp.broadcast_to(station_ids(cfg), (n, L, L))
    msg = jnp.where(is_central, 0.0, message[:, None, :]) if cfg.comm else jnp.zeros((n, L, cfg.message_dim))
    extra = jnp.where(is_central, obs.central[:, None, :], 0.0)
    return jnp.concatenate([obs.agents, ids, msg, extra], axis=-1)


def input_size(config: TrainConfig) -> int:
    L = config.env.n_stations
    return config.env.agent_obs_size + L + config.message_dim + config.env.central_obs_size


def critic_input_size(config: TrainConfig) -> int:
    """The critic's input width: the actors' (:func:`input_size`), plus the truth features
    with ``critic_truth`` (:mod:`dpdjax.privileged`)."""
    return input_size(config) + (privileged.SIZE if config.critic_truth else 0)


def episode_truth(parts: Components, state, env_params: EnvParams) -> Array | None:
    """The critic's truth features of a batch of states [N, L, F] (``critic_truth``), else None."""
    if not parts.config.critic_truth:
        return None
    return jax.vmap(lambda world, st: privileged.critic_truth(parts.env, world, st))(env_params.world, state.stations)


def init_carry(config: TrainConfig, n: int) -> Carry:
    L, H = config.env.n_stations, config.hidden
    return Carry(actor=jnp.zeros((n, L, H)), critic=jnp.zeros((n, L, H)), encoder=jnp.zeros((n, H)))


def init_params(parts: Components, key: Array):
    cfg = parts.config
    L = cfg.env.n_stations
    k1, k2, k3, k4 = jax.random.split(key, 4)
    carry = init_carry(cfg, 1)
    x = jnp.zeros((1, L, input_size(cfg)))
    first = jnp.ones((1, L), bool)
    return {
        "actor": parts.nets.actor.init(k1, carry.actor, x, first),
        "critic": parts.nets.critic.init(k2, carry.critic, jnp.zeros((1, L, critic_input_size(cfg))), first),
        "encoder": parts.nets.encoder.init(k3, carry.encoder, jnp.zeros((1, cfg.env.central_obs_size)),
                                             jnp.ones((1,), bool)),
        "decoder": parts.nets.decoder.init(k4, jnp.zeros((1, cfg.message_dim + decoder_view_size(cfg) + L))),
    }


def network_step(parts: Components, params, carry: Carry, obs: Observation, first: Array, eps: Array,
                 *, with_critic: bool = True, truth: Array | None = None):
    """One time step of every network.  Returns (carry', logits [N,L,A], q [N,L,A] | None,
    encoder_out [N, 2d], message [N, d]).

    ``truth`` [N, L, F]: the critic's truth features (``critic_truth``; the critic alone reads
    them, appended to its input), else None."""
    nets = parts.nets
    h_enc, enc_out = nets.encoder.apply(params["encoder"], carry.encoder, obs.central, first)
    message = sample_message(enc_out, eps)
    x = agent_inputs(parts, obs, message)
    # The actor reads the message but does not train the encoder (eq. 23 trains it with L).
    x_actor = agent_inputs(parts, obs, jax.lax.stop_gradient(message))
    first_l = jnp.broadcast_to(first[:, None], x.shape[:2])
    h_act, logits = nets.actor.apply(params["actor"], carry.actor, x_actor, first_l)
    if with_critic:
        if parts.config.critic_truth:
            if truth is None:
                raise ValueError("truth: critic_truth=True needs the critic's truth features")
            x = jnp.concatenate([x, truth.astype(x.dtype)], axis=-1)
        h_crit, q = nets.critic.apply(params["critic"], carry.critic, x, first_l)
    else:
        h_crit, q = carry.critic, None
    return Carry(actor=h_act, critic=h_crit, encoder=h_enc), logits, q, enc_out, message


def forward_sequence(parts: Components, params, traj: Trajectory, *, with_hidden: bool = False):
    """Re-run every network over a trajectory (same code as the rollout): time-major outputs
    (logits [T,N,L,A], q [T,N,L,A], encoder_out [T,N,2d], message [T,N,d]), and with
    ``with_hidden`` the actor's recurrent state after each step [T,N,L,H] as a fifth."""
    n = traj.first.shape[1]

    def body(carry, inp):
        obs, first, eps, truth = inp
        carry, logits, q, enc_out, message = network_step(parts, params, carry, obs, first, eps, truth=truth)
        out = (logits, q, enc_out, message) + ((carry.actor,) if with_hidden else ())
        return carry, out

    _, out = jax.lax.scan(body, init_carry(parts.config, n), (traj.obs, traj.first, traj.eps, traj.truth))
    return out


def decoder_view_size(config: TrainConfig) -> int:
    """Width of the vice station's part of the decoder's input: its observation o^v, or (with
    ``decoder_input="history"``) its actor's recurrent state, a summary of rho^v."""
    return config.hidden if config.decoder_input == "history" else config.env.agent_obs_size


# ---------------------------------------------------------------------------------------
# ROLLOUT
# ---------------------------------------------------------------------------------------
def broadcast_world(world: World, n: int) -> EnvParams:
    """The same world for ``n`` environments (a leading batch axis on every leaf)."""
    return EnvParams(world=jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), world))


def sample_env_params(parts: Components, key: Array, n: int) -> EnvParams:
    """Per-environment worlds: the default map, or random maps (``random_worlds``)."""
    cfg = parts.config
    if cfg.random_worlds:
        draw = lambda k: World.random(k, **cfg.map_kwargs)
        return EnvParams(world=jax.vmap(draw)(jax.random.split(key, n)))
    return broadcast_world(World.default(cfg.env.n_emitters), n)


SAMPLE, GREEDY, RANDOM = 0, 1, 2  # rollout modes


def rollout(parts: Components, params, key: Array, *, n_envs: int, mode=SAMPLE,
            env_params: EnvParams | None = None, store_truth: bool = True) -> Trajectory:
    """Run ``n_envs`` fresh episodes of ``t_max`` steps.

    ``store_truth`` (static): with ``critic_truth``, store the critic's truth features in
    ``Trajectory.truth`` (the learner needs them; an evaluation, which runs no critic, passes
    False and its ``truth`` is None).

    mode (may be traced): SAMPLE (training: stochastic actions and messages), GREEDY
    (evaluation: argmax actions, message = its mean) or RANDOM (uniform random actions: the
    random baseline, on the same starts and noise as GREEDY for the same key).
    """
    cfg = parts.config
    env = parts.env
    T, L, d = cfg.env.t_max, cfg.env.n_stations, cfg.message_dim
    k_world, k_reset, k_steps = jax.random.split(key, 3)
    if env_params is None:
        env_params = sample_env_params(parts, k_world, n_envs)
    env_params = shard_episodes(env_params, parts.mesh)
    obs, state = jax.vmap(env.reset)(shard_episodes(jax.random.split(k_reset, n_envs), parts.mesh), env_params)
    mode = jnp.asarray(mode)

    def body(c, k):
        carry, obs, state, first = shard_episodes(c, parts.mesh)
        k_eps, k_act, k_env = jax.random.split(k, 3)
        eps = jnp.where(mode == SAMPLE, jax.random.normal(k_eps, (n_envs, d)), 0.0)
        carry, logits, _, _, _ = network_step(parts, params, carry, obs, first, eps, with_critic=False)
        sampled = jax.random.categorical(k_act, logits)
        uniform = jax.random.randint(k_act, (n_envs, L), 0, cfg.env.n_actions)
        actions = jnp.select([mode == SAMPLE, mode == GREEDY], [sampled, jnp.argmax(logits, -1)], uniform)
        actions = actions.astype(jnp.int32)
        log_probs = jnp.take_along_axis(jax.nn.log_softmax(logits), actions[..., None], -1)[..., 0]
        obs2, state2, reward, done, info = jax.vmap(env.step)(jax.random.split(k_env, n_envs), state, actions,
                                                              env_params)
        step = Trajectory(obs=obs, first=first, eps=eps, actions=actions, log_probs=log_probs, rewards=reward,
                          dones=done, bounds=info["bound"], prev_bounds=state.bound, in_low_snr=info["in_low_snr"],
                          stations=state2.stations,
                          truth=episode_truth(parts, state, env_params) if store_truth else None)
        return (carry, obs2, state2, jnp.zeros_like(first)), step

    init = (init_carry(cfg, n_envs), obs, state, jnp.ones((n_envs,), bool))
    _, traj = jax.lax.scan(body, init, jax.random.split(k_steps, T))
    return shard_episodes(traj, parts.mesh, axis=1)


# ---------------------------------------------------------------------------------------
# LOSS AND UPDATE
# ---------------------------------------------------------------------------------------
def learning_rewards(parts: Components, traj: Trajectory, hp: HParams) -> Array:
    """The rewards the learner optimises: the environment's, or potential-shaped.  [T, N].

    The environment's reward is r_t = -log10 B_{t+1} (B capped at ``bound_cap``). Shaping adds
    F_t = gamma Phi(s_{t+1}) - Phi(s_t) with Phi(s) = -log10 B(s) / (1 - gamma) (Ng, Harada and
    Russell 1999), which turns a step's reward into the bound's improvement,
    r_t + F_t = (log10 B_t - log10 B_{t+1}) / (1 - gamma), so each move is credited at once.

    ``config.shaping``:
      "exact": Phi of a terminal state is 0 (the TD targets do not bootstrap past ``done``),
        so on the last step r_T-1 + F = log10 B_{T-1} / (1 - gamma) - log10 B_T. The shaping
        terms of an episode then sum (discounted) to -Phi(s_0), which no action changes: every
        policy's shaped return is its environment return minus the same constant, and the
        ranking of policies is the environment's (docs/design.md section 6).
      "terminal_bonus": the former variant, which keeps gamma Phi(s_T) on the last step: a
        bonus gamma^T (-log10 B_T) / (1 - gamma) on the final bound, seen from the start,
        so the learner optimises another objective.
      "none": the environment's r_t.
    """
    mode = parts.config.shaping
    if mode == "none":
        return traj.rewards
    c = 1.0 / (1.0 - hp.gamma)
    log_prev = jnp.log10(jnp.minimum(traj.prev_bounds, parts.env.config.bound_cap))
    log_next = jnp.log10(jnp.minimum(traj.bounds, parts.env.config.bound_cap))
    shaped = (log_prev - log_next) * c
    if mode == "exact":  # remove gamma Phi(s_{t+1}) where s_{t+1} is terminal
        shaped = shaped + traj.dones.astype(shaped.dtype) * hp.gamma * log_next * c
    return shaped


class Targets(NamedTuple):
    returns: Array  # [T, N] TD(lambda) targets for Q_tot
    advantages: Array  # [T, N, L] eq. 25, normalised


def compute_targets(parts: Components, params, traj: Trajectory, hp: HParams) -> Targets:
    logits, q, _, _ = forward_sequence(parts, params, traj)
    pi = jax.nn.softmax(logits)
    v_agents = jnp.sum(pi * q, -1)  # [T, N, L]
    v_tot = vdn_mix(v_agents)  # E_pi Q_tot
    next_v = jnp.concatenate([v_tot[1:], jnp.zeros_like(v_tot[:1])], 0)
    returns = lambda_returns(learning_rewards(parts, traj, hp), traj.dones, next_v, gamma=hp.gamma, lam=hp.td_lambda)
    if parts.config.advantage == "eq25":
        adv = counterfactual_advantage(q, pi, traj.actions)
    elif parts.config.advantage == "eq25_lambda":
        q_tot = vdn_mix(jnp.take_along_axis(q, traj.actions[..., None], -1)[..., 0])
        adv = counterfactual_advantage(q, pi, traj.actions) + (returns - q_tot)[..., None]
    else:
        adv = jnp.broadcast_to((returns - v_tot)[..., None], traj.actions.shape)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    return Targets(returns=jax.lax.stop_gradient(returns), advantages=jax.lax.stop_gradient(adv))


def loss_fn(params, parts: Components, traj: Trajectory, targets: Targets, hp: HParams):
    """The total loss and its parts on a (minibatch of a) trajectory."""
    cfg = parts.config
    L, c = cfg.env.n_stations, cfg.env.central
    history = cfg.decoder_input == "history"
    logits, q, enc_out, message, *hidden = forward_sequence(parts, params, traj, with_hidden=history)
    q_taken = jnp.take_along_axis(q, traj.actions[..., None], -1)[..., 0]
    l_td = td_loss(vdn_mix(q_taken), targets.returns)
    l_pi, (entropy, approx_kl) = policy_loss(logits, traj.actions, traj.log_probs, targets.advantages,
                                             clip_eps=hp.clip_eps, ent_coef=hp.ent_coef)
    kl_dims = gaussian_kl(enc_out, hp.prior_std)  # [T, N, d]
    vice = jnp.arange(L) != c
    # q(a^v | m_c, view of rho^v): the current observation, or the actor's state (held fixed:
    # the bottleneck trains the encoder and the decoder, not the actor)
    view = jax.lax.stop_gradient(hidden[0]) if history else traj.obs.agents
    dec_in = jnp.concatenate([jnp.broadcast_to(message[:, :, None, :], message.shape[:2] + (L, cfg.message_dim)),
                              view, jnp.broadcast_to(station_ids(cfg), message.shape[:2] + (L, L))], -1)
    dec_logits = parts.nets.decoder.apply(params["decoder"], dec_in)
    log_q = jnp.take_along_axis(jax.nn.log_softmax(dec_logits), traj.actions[..., None], -1)[..., 0]
    neg_log_q = -jnp.sum(log_q * vice) / (jnp.sum(vice) * log_q.shape[0] * log_q.shape[1])
    kl = jnp.mean(jnp.sum(kl_dims, -1))
    l_ib = neg_log_q + hp.ib_beta * kl
    if not cfg.comm:
        l_ib = jnp.zeros(())
    total = l_pi + hp.vf_coef * (l_td + hp.ib_lambda * l_ib)
    parts_out = dict(td_loss=l_td, pg_loss=l_pi, entropy=entropy, approx_kl=approx_kl, ib_loss=l_ib,
                     ib_kl=kl, ib_neg_log_q=neg_log_q, kl_dims=jnp.mean(kl_dims, (0, 1)))
    if cfg.rule_imitation:  # static: the programs without it are unchanged
        rule_ce = -jnp.mean(jax.nn.log_softmax(logits)[..., parts.env.rule_index])
        total = total + cfg.rule_imitation * rule_ce
        parts_out["rule_ce"] = rule_ce
    return total, parts_out


def gradient_step(parts: Components, params, opt_state, traj: Trajectory, targets: Targets, hp: HParams,
                  idx: Array, lr_scale: Array | float = 1.0):
    """One Adam step on the minibatch of episodes ``idx`` [B] of a rollout, at ``hp.lr * lr_scale``.

    Returns (params', opt_state', loss parts): the parts of :func:`loss_fn` as a dict.
    """
    take = lambda x: jnp.take(x, idx, axis=1)
    mtraj, mtargets = shard_episodes((jax.tree.map(take, traj), jax.tree.map(take, targets)), parts.mesh, axis=1)
    (_, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, parts, mtraj, mtargets, hp)
    updates, opt_state = make_optimizer(hp, lr_scale).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, aux


def update_step(parts: Components, runner: RunnerState, hp: HParams) -> Tuple[RunnerState, Dict[str, Array]]:
    """One update: rollout, targets, then n_epochs x n_minibatches :func:`gradient_step` s.

    With ``TrainConfig.pipeline`` the update learns from ``runner.pending`` (the previous
    update's rollout) and keeps its own rollout as the next ``pending``; the two halves
    (:func:`rollout`, :func:`learn`) then share no data, and :mod:`dpdjax.stages` runs them
    at the same time on two devices.

    Returns (runner', metrics): scalars per update (losses, training-rollout return and bounds,
    message size).
    """
    cfg = parts.config
    key, k_roll, k_perm = jax.random.split(runner.key, 3)
    traj = rollout(parts, runner.params, k_roll, n_envs=cfg.n_envs, mode=SAMPLE)
    pending = None
    if cfg.pipeline:  # learn from the previous update's rollout; this one's waits for the next update
        traj, pending = runner.pending, traj
    params, opt_state, metrics = learn(parts, runner, traj, hp, k_perm)
    return advance(parts, runner, key, params, opt_state, pending), metrics


def learn(parts: Components, runner: RunnerState, traj: Trajectory, hp: HParams, k_perm: Array):
    """The learning half of an update: targets from ``traj`` under ``runner.params``, then
    n_epochs x n_minibatches :func:`gradient_step` s (minibatches drawn with ``k_perm``).
    Returns (params', opt_state', metrics)."""
    cfg = parts.config
    targets = compute_targets(parts, runner.params, traj, hp)
    mb = cfg.n_envs // cfg.n_minibatches
    lr_scale = lr_factor(cfg, runner.update)
    if cfg.ent_decay_start < 1.0:  # static: the programs without the decay are unchanged
        hp = hp.replace(ent_coef=hp.ent_coef * ent_factor(cfg, runner.update))

    def epoch(carry, k):
        perm = jax.random.permutation(k, cfg.n_envs).reshape(cfg.n_minibatches, mb)

        def minibatch(carry, idx):
            params, opt_state, aux = gradient_step(parts, *carry, traj, targets, hp, idx, lr_scale)
            return (params, opt_state), aux

        return jax.lax.scan(minibatch, carry, perm)

    (params, opt_state), aux = jax.lax.scan(epoch, (runner.params, runner.opt_state),
                                            jax.random.split(k_perm, cfg.n_epochs))
    aux = jax.tree.map(lambda x: jnp.mean(x, axis=(0, 1)), aux)
    size = message_size(aux.pop("kl_dims"))
    bits, active = size.bits, size.active_dims.astype(jnp.float32)
    if not cfg.comm:  # naive agents send nothing: the (untrained) encoder's KL is not a message
        bits, active = jnp.zeros_like(bits), jnp.zeros_like(active)
        aux = dict(aux, ib_kl=jnp.zeros_like(aux["ib_kl"]), ib_neg_log_q=jnp.zeros_like(aux["ib_neg_log_q"]))
    metrics = dict(aux, episode_return=jnp.mean(jnp.sum(traj.rewards, 0)),
                   final_bound=jnp.mean(traj.bounds[-1]), mean_bound=jnp.mean(traj.bounds),
                   final_in_low_snr=jnp.mean(traj.in_low_snr[-1]), message_bits=bits,
                   message_active_dims=active)
    return params, opt_state, metrics


def advance(parts: Components, runner: RunnerState, key: Array, params, opt_state, pending=None) -> RunnerState:
    """The runner after an update: the new parameters and optimiser state, the key chain's
    next ``key``, one more update done, the moving average moved, ``pending`` kept."""
    average = None
    if runner.average is not None:  # Polyak averaging (TrainConfig.param_average)
        average = optax.incremental_update(params, runner.average, 1.0 - parts.config.param_average)
    return RunnerState(params=params, opt_state=opt_state, key=key, update=runner.update + 1, average=average,
                       pending=pending)


def init_runner(parts: Components, key: Array, hp: HParams) -> RunnerState:
    """Fresh parameters and optimiser state; the runner's key chain starts from ``key``.

    One compiled program (the same values as running the initialisers op by op, a few
    seconds less at every start: eager flax initialisation compiles each operation alone).
    """
    def init(key):
        k_params, k_run = jax.random.split(key)
        params = init_params(parts, k_params)
        pending = None
        if parts.config.pipeline:  # the first update's rollout, with the initial parameters
            k_run, k_first = jax.random.split(k_run)
            pending = rollout(parts, params, k_first, n_envs=parts.config.n_envs, mode=SAMPLE)
        return RunnerState(params=params, opt_state=make_optimizer(hp).init(params), key=k_run,
                           update=jnp.zeros((), jnp.int32),
                           average=params if parts.config.param_average > 0 else None, pending=pending)

    return jax.jit(init)(key)


REPORTED = ("final_bound", "episode_return")  # the metrics an update reports to the host as it ends


def run_updates(parts: Components, runner: RunnerState, hp: HParams, n_updates: int,
                report: Callable[..., None] | None = None, step: Callable | None = None):
    """``n_updates`` updates as one ``lax.scan``: (runner', metrics with a leading [n_updates] axis).
    The one loop that :func:`make_train`, :func:`make_chunk` and :func:`dpdjax.stages.make_chunk` share.

    ``report``: called on the host as each update ends, ``report(update, final_bound,
    episode_return)`` (NumPy scalars; ``update`` counts updates done), through
    ``jax.debug.callback``, so a progress display moves every update without leaving the
    compiled loop. It changes no result. ``step``: ``step(runner, hp) -> (runner', metrics)``,
    one update (default :func:`update_step` on ``parts``).
    """
    step = step if step is not None else (lambda r, hp: update_step(parts, r, hp))

    def body(r, _):
        r, metrics = step(r, hp)
        if report is not None:
            jax.debug.callback(report, r.update, *(metrics[k] for k in REPORTED))
        return r, metrics

    return jax.lax.scan(body, runner, None, length=n_updates)


def make_chunk(config: TrainConfig, n_updates: int, mesh: Mesh | None = None,
               report: Callable[..., None] | None = None):
    """A jitted ``chunk(runner, hp) -> (runner, metrics [n_updates])``: :func:`run_updates`
    (episodes split over ``mesh`` if given; ``report`` as there)."""
    parts = make_components(config, mesh)
    return jax.jit(lambda runner, hp: run_updates(parts, runner, hp, n_updates, report))


def make_train(config: TrainConfig, mesh: Mesh | None = None):
    """Return a pure ``train(key, hparams=HParams()) -> (RunnerState, metrics [n_updates])``
    (episodes split over ``mesh`` if given).

    Jittable and vmappable over keys and hparams:
      >>> train = jax.jit(make_train(PRESETS["smoke"].config))
      >>> runner, metrics = train(jax.random.PRNGKey(0), HParams())
      >>> seeds = jax.jit(jax.vmap(make_train(PRESETS["smoke"].config), in_axes=(0, None)))
    """
    parts = make_components(config, mesh)

    def train(key: Array, hparams: HParams = HParams()):
        return run_updates(parts, init_runner(parts, key, hparams), hparams, config.n_updates)

    return train
