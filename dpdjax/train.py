"""The jitted VDN / information-bottleneck actor-critic trainer (paper Algorithm 1).

``make_train(config)`` returns a pure ``train(key, hparams)``: a ``lax.scan`` over updates,
each a vmapped rollout of ``n_envs`` episodes (a ``lax.scan`` over ``t_max`` steps) followed
by ``n_epochs`` x ``n_minibatches`` gradient steps on

    L = L_actor + vf_coef (L_TD + lambda L_IB)                          (eqs. 20, 23, 24-26)

It is jittable and vmappable over seeds and over the traced :class:`HParams`. The CLI runs the
same update in jitted chunks with orbax checkpoints between them:

    python -m dpdjax.train --preset {smoke,paper} --seed N --out DIR [--resume] [--no-comm]

Each update's rollout starts fresh episodes (``t_max`` steps, all environments in step), so a
rollout is exactly one episode per environment.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Dict, NamedTuple, Tuple

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.sharding import Mesh

from dpdjax.agents.losses import counterfactual_advantage, lambda_returns, policy_loss, td_loss
from dpdjax.agents.messaging import gaussian_kl, message_size, sample_message
from dpdjax.agents.mixer import vdn_mix
from dpdjax.agents.networks import AgentNetworks, make_networks
from dpdjax.env import EnvConfig, EnvParams, LocationEnv, Observation
from dpdjax.physics import World
from dpdjax.sharding import check_divisible, shard_episodes

Array = jax.Array


# ---------------------------------------------------------------------------------------
# CONFIGURATION
# ---------------------------------------------------------------------------------------
@struct.dataclass
class HParams:
    """Traced hyperparameters: sweep or vmap them without recompiling.

    Attributes:
      lr: Adam learning rate.
      gamma: discount (eq. 16).
      td_lambda: lambda of the TD(lambda) targets.
      ent_coef: entropy bonus weight.
      clip_eps: policy ratio clip.
      vf_coef: weight of L_TD + lambda L_IB against the actor loss.
      ib_lambda: lambda of eq. 23.
      ib_beta: beta of eq. 22 (compression weight).
      prior_std: s, the std of the message prior N(0, s^2).
      max_grad_norm: global gradient-norm clip.
    """

    lr: float = 1e-3
    gamma: float = 0.95
    td_lambda: float = 0.8
    ent_coef: float = 0.01
    clip_eps: float = 0.2
    vf_coef: float = 0.5
    ib_lambda: float = 0.1
    ib_beta: float = 0.01
    prior_std: float = 1.0
    max_grad_norm: float = 1.0


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static training structure (shapes, loop lengths). Hashable.

    Attributes:
      env: the environment's static config (stations, t_max, actions).
      n_envs: parallel episodes per update (>= 1).
      n_updates: updates in total.
      n_epochs, n_minibatches: gradient passes over each rollout (minibatches split envs).
      hidden: GRU / MLP width.
      message_dim: d, the message size (real numbers) before the bottleneck.
      comm: send the central station's message (False: the paper's naive agents).
      chunk_updates: updates per jitted chunk (one checkpoint per chunk).
      eval_episodes: evaluation starts for the summary (fixed key ``eval_seed``).
      random_worlds: draw a random map per environment each update (``World.random``);
        evaluation then runs on held-out random maps (keys from ``eval_seed``).
      random_emitter: with ``random_worlds``, the emitter is uniform in the central half of
        each map (only the central station's DPD estimate reveals it).
      n_regions: low-SNR bumps per random map.
      shaping: learn from the potential-shaped reward (see :func:`shaped_rewards`).
      advantage: "eq25", the paper's A_i = Q_i(a_i) - E_pi Q_i; or "gae", the TD(lambda)
        return minus E_pi Q_tot, shared by all stations (a lower-variance team advantage).
      vice_ids: give every station a one-hot station id (the shared networks can then learn a
        fixed role per vice station). False: vice stations are interchangeable (identical
        input but for their own observations and the message; only the central station is
        marked), so one vice policy serves any number of vice stations, and vice stations can
        tell their roles apart only from their own observations or the central station's message.
    """

    env: EnvConfig = EnvConfig()
    n_envs: int = 256
    n_updates: int = 200
    n_epochs: int = 2
    n_minibatches: int = 4
    hidden: int = 64
    message_dim: int = 8
    comm: bool = True
    chunk_updates: int = 20
    eval_episodes: int = 256
    eval_seed: int = 12345
    random_worlds: bool = False
    random_emitter: bool = False
    n_regions: int = 8
    advantage: str = "eq25_lambda"
    shaping: bool = True
    vice_ids: bool = True

    def __post_init__(self):
        def bad(field, msg):
            raise ValueError(f"{field}: {msg}")
        for name in ("n_envs", "n_updates", "n_epochs", "n_minibatches", "hidden", "message_dim",
                     "chunk_updates", "eval_episodes", "n_regions"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                bad(name, f"must be an integer >= 1, got {v!r}")
        for name in ("comm", "random_worlds", "random_emitter", "shaping", "vice_ids"):
            if not isinstance(getattr(self, name), bool):
                bad(name, f"must be True or False, got {getattr(self, name)!r}")
        if self.n_envs % self.n_minibatches:
            bad("n_minibatches", f"must divide n_envs = {self.n_envs}, got {self.n_minibatches}")
        if self.advantage not in ("eq25", "eq25_lambda", "gae"):
            bad("advantage", f"must be 'eq25', 'eq25_lambda' or 'gae', got {self.advantage!r}")
        if self.random_emitter and not self.random_worlds:
            bad("random_emitter", "needs random_worlds=True")
        if not isinstance(self.env, EnvConfig):
            bad("env", f"must be an EnvConfig, got {type(self.env).__name__}")

    @property
    def n_chunks(self) -> int:
        return -(-self.n_updates // self.chunk_updates)

    @property
    def env_steps_per_update(self) -> int:
        return self.n_envs * self.env.t_max


PRESETS: Dict[str, TrainConfig] = {
    # Small and fast: finishes in well under 90 s on 2 cores, compile included.
    "smoke": TrainConfig(env=EnvConfig(t_max=30), n_envs=64, n_updates=60, n_epochs=2, n_minibatches=2,
                         hidden=32, message_dim=4, chunk_updates=15, eval_episodes=256),
    # Seconds of compute, for tests of the CLI's checkpointing and resume.
    "test": TrainConfig(env=EnvConfig(t_max=8), n_envs=16, n_updates=6, n_epochs=1, n_minibatches=2,
                        hidden=16, message_dim=2, chunk_updates=2, eval_episodes=32),
    # The paper's scenario: 3 stations, t_max 100, the default world. ~11 minutes on 2 cores.
    # Interchangeable vice stations (no station ids): which of the ring's three gaps a vice
    # station should take depends on where the others are, which only the central station
    # sees, so that is what a message can carry. A 2000 m move lets a station hop across the
    # forbidden disc to another gap in one step (receivers are off while moving) instead of
    # crawling through the low-SNR clusters between gaps.
    "paper": TrainConfig(env=EnvConfig(n_stations=3, t_max=100, distances=(100.0, 300.0, 800.0, 2000.0)),
                         n_envs=128, n_updates=300, n_epochs=2, n_minibatches=2, hidden=64, message_dim=8,
                         chunk_updates=25, eval_episodes=256, vice_ids=False),
}
# The paper's scenario on a distribution of maps: a random emitter position and random low-SNR
# regions per episode, evaluated on held-out maps. Vice stations learn where the emitter is only
# from their own signals or the central station's message.
PRESETS["paper_random"] = dataclasses.replace(PRESETS["paper"], random_worlds=True, random_emitter=True)

# Traced hyperparameters of each preset (others: HParams()). The paper presets keep more
# entropy: with ent_coef 0.01 the stations commit early to two sharing one gap.
PRESET_HPARAMS: Dict[str, HParams] = {
    "paper": HParams(ent_coef=0.03),
    "paper_random": HParams(ent_coef=0.03),
}


def preset_hparams(name: str) -> HParams:
    """The HParams a preset trains with (``PRESET_HPARAMS``, default ``HParams()``)."""
    return PRESET_HPARAMS.get(name, HParams())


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


@struct.dataclass
class RunnerState:
    """Everything a chunk of training carries (and a checkpoint stores)."""

    params: Any
    opt_state: Any
    key: Array
    update: Array  # [] int32, updates done


class Learner(NamedTuple):
    """Static pieces assembled from a config (no arrays). ``mesh``: split episodes over these
    devices (:mod:`dpdjax.sharding`); None runs on the default device."""

    config: TrainConfig
    env: LocationEnv
    nets: AgentNetworks
    mesh: Mesh | None = None


def make_learner(config: TrainConfig, mesh: Mesh | None = None) -> Learner:
    check_divisible(config.n_envs, mesh, "n_envs")
    check_divisible(config.n_envs // config.n_minibatches, mesh, "n_minibatches")
    check_divisible(config.eval_episodes, mesh, "eval_episodes")
    env = LocationEnv(config.env)
    nets = make_networks(n_actions=config.env.n_actions, hidden=config.hidden, message_dim=config.message_dim)
    return Learner(config=config, env=env, nets=nets, mesh=mesh)


def make_optimizer(hp: HParams) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(hp.max_grad_norm), optax.adam(hp.lr, eps=1e-5))


# ---------------------------------------------------------------------------------------
# NETWORK PLUMBING
# ---------------------------------------------------------------------------------------
def station_ids(config: TrainConfig) -> Array:
    """The id part of each station's input.  [L, L]: one-hot rows, or (``vice_ids=False``)
    the central station's one-hot row and zero rows for the vice stations."""
    L, c = config.env.n_stations, config.env.central
    eye = jnp.eye(L)
    return eye if config.vice_ids else eye * (jnp.arange(L) == c)[:, None]


def agent_inputs(learner: Learner, obs: Observation, message: Array) -> Array:
    """Per-station network input [N, L, D]: own features, station id, message (vice stations),
    the central station's full view (central station only)."""
    cfg = learner.config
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


def init_carry(config: TrainConfig, n: int) -> Carry:
    L, H = config.env.n_stations, config.hidden
    return Carry(actor=jnp.zeros((n, L, H)), critic=jnp.zeros((n, L, H)), encoder=jnp.zeros((n, H)))


def init_params(learner: Learner, key: Array):
    cfg = learner.config
    L = cfg.env.n_stations
    k1, k2, k3, k4 = jax.random.split(key, 4)
    carry = init_carry(cfg, 1)
    x = jnp.zeros((1, L, input_size(cfg)))
    first = jnp.ones((1, L), bool)
    return {
        "actor": learner.nets.actor.init(k1, carry.actor, x, first),
        "critic": learner.nets.critic.init(k2, carry.critic, x, first),
        "encoder": learner.nets.encoder.init(k3, carry.encoder, jnp.zeros((1, cfg.env.central_obs_size)),
                                             jnp.ones((1,), bool)),
        "decoder": learner.nets.decoder.init(k4, jnp.zeros((1, cfg.message_dim + cfg.env.agent_obs_size + L))),
    }


def network_step(learner: Learner, params, carry: Carry, obs: Observation, first: Array, eps: Array,
                 *, with_critic: bool = True):
    """One time step of every network.  Returns (carry', logits [N,L,A], q [N,L,A] | None,
    encoder_out [N, 2d], message [N, d])."""
    nets = learner.nets
    h_enc, enc_out = nets.encoder.apply(params["encoder"], carry.encoder, obs.central, first)
    message = sample_message(enc_out, eps)
    x = agent_inputs(learner, obs, message)
    # The actor reads the message but does not train the encoder (eq. 23 trains it with L).
    x_actor = agent_inputs(learner, obs, jax.lax.stop_gradient(message))
    first_l = jnp.broadcast_to(first[:, None], x.shape[:2])
    h_act, logits = nets.actor.apply(params["actor"], carry.actor, x_actor, first_l)
    if with_critic:
        h_crit, q = nets.critic.apply(params["critic"], carry.critic, x, first_l)
    else:
        h_crit, q = carry.critic, None
    return Carry(actor=h_act, critic=h_crit, encoder=h_enc), logits, q, enc_out, message


def forward_sequence(learner: Learner, params, traj: Trajectory):
    """Re-run every network over a trajectory (same code as the rollout): time-major outputs."""
    n = traj.first.shape[1]

    def body(carry, inp):
        obs, first, eps = inp
        carry, logits, q, enc_out, message = network_step(learner, params, carry, obs, first, eps)
        return carry, (logits, q, enc_out, message)

    _, out = jax.lax.scan(body, init_carry(learner.config, n), (traj.obs, traj.first, traj.eps))
    return out


# ---------------------------------------------------------------------------------------
# ROLLOUT
# ---------------------------------------------------------------------------------------
def broadcast_world(world: World, n: int) -> EnvParams:
    """The same world for ``n`` environments (a leading batch axis on every leaf)."""
    return EnvParams(world=jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), world))


def sample_env_params(learner: Learner, key: Array, n: int) -> EnvParams:
    """Per-environment worlds: the default map, or random maps (``random_worlds``)."""
    cfg = learner.config
    if cfg.random_worlds:
        draw = lambda k: World.random(k, n_regions=cfg.n_regions, random_emitter=cfg.random_emitter)
        return EnvParams(world=jax.vmap(draw)(jax.random.split(key, n)))
    return broadcast_world(World.default(), n)


SAMPLE, GREEDY, RANDOM = 0, 1, 2  # rollout modes


def rollout(learner: Learner, params, key: Array, *, n_envs: int, mode=SAMPLE,
            env_params: EnvParams | None = None) -> Trajectory:
    """Run ``n_envs`` fresh episodes of ``t_max`` steps.

    mode (may be traced): SAMPLE (training: stochastic actions and messages), GREEDY
    (evaluation: argmax actions, message = its mean) or RANDOM (uniform random actions: the
    random baseline, on the same starts and noise as GREEDY for the same key).
    """
    cfg = learner.config
    env = learner.env
    T, L, d = cfg.env.t_max, cfg.env.n_stations, cfg.message_dim
    k_world, k_reset, k_steps = jax.random.split(key, 3)
    if env_params is None:
        env_params = sample_env_params(learner, k_world, n_envs)
    env_params = shard_episodes(env_params, learner.mesh)
    obs, state = jax.vmap(env.reset)(shard_episodes(jax.random.split(k_reset, n_envs), learner.mesh), env_params)
    mode = jnp.asarray(mode)

    def body(c, k):
        carry, obs, state, first = shard_episodes(c, learner.mesh)
        k_eps, k_act, k_env = jax.random.split(k, 3)
        eps = jnp.where(mode == SAMPLE, jax.random.normal(k_eps, (n_envs, d)), 0.0)
        carry, logits, _, _, _ = network_step(learner, params, carry, obs, first, eps, with_critic=False)
        sampled = jax.random.categorical(k_act, logits)
        uniform = jax.random.randint(k_act, (n_envs, L), 0, cfg.env.n_actions)
        actions = jnp.select([mode == SAMPLE, mode == GREEDY], [sampled, jnp.argmax(logits, -1)], uniform)
        actions = actions.astype(jnp.int32)
        log_probs = jnp.take_along_axis(jax.nn.log_softmax(logits), actions[..., None], -1)[..., 0]
        obs2, state2, reward, done, info = jax.vmap(env.step)(jax.random.split(k_env, n_envs), state, actions,
                                                              env_params)
        step = Trajectory(obs=obs, first=first, eps=eps, actions=actions, log_probs=log_probs, rewards=reward,
                          dones=done, bounds=info["bound"], prev_bounds=state.bound, in_low_snr=info["in_low_snr"],
                          stations=state2.stations)
        return (carry, obs2, state2, jnp.zeros_like(first)), step

    init = (init_carry(cfg, n_envs), obs, state, jnp.ones((n_envs,), bool))
    _, traj = jax.lax.scan(body, init, jax.random.split(k_steps, T))
    return shard_episodes(traj, learner.mesh, axis=1)


# ---------------------------------------------------------------------------------------
# LOSS AND UPDATE
# ---------------------------------------------------------------------------------------
def shaped_rewards(learner: Learner, traj: Trajectory, hp: HParams) -> Array:
    """The rewards the learner optimises.  [T, N].

    Without shaping, the environment's r_t = -log10 B_{t+1}. With shaping, the potential-based
    term gamma Phi(s_{t+1}) - Phi(s_t) (Ng, Harada and Russell 1999) with
    Phi(s) = -log10 B(s) / (1 - gamma) is added, which gives exactly
    r'_t = (log10 B_t - log10 B_{t+1}) / (1 - gamma): the improvement of the bound, free of its
    level, so each move is credited at once. Over an episode the shaping terms telescope to
    gamma^T Phi(s_T) - Phi(s_0): the start is fixed by the environment and the end term
    rewards a good final geometry, so the ranking of policies by the environment's return is
    kept up to a bonus on the final bound (the quantity the summary reports).
    """
    if not learner.config.shaping:
        return traj.rewards
    c = 1.0 / (1.0 - hp.gamma)
    return (jnp.log10(jnp.minimum(traj.prev_bounds, learner.env.config.bound_cap))
            - jnp.log10(jnp.minimum(traj.bounds, learner.env.config.bound_cap))) * c


class Targets(NamedTuple):
    returns: Array  # [T, N] TD(lambda) targets for Q_tot
    advantages: Array  # [T, N, L] eq. 25, normalised


def compute_targets(learner: Learner, params, traj: Trajectory, hp: HParams) -> Targets:
    logits, q, _, _ = forward_sequence(learner, params, traj)
    pi = jax.nn.softmax(logits)
    v_agents = jnp.sum(pi * q, -1)  # [T, N, L]
    v_tot = vdn_mix(v_agents)  # E_pi Q_tot
    next_v = jnp.concatenate([v_tot[1:], jnp.zeros_like(v_tot[:1])], 0)
    returns = lambda_returns(shaped_rewards(learner, traj, hp), traj.dones, next_v, gamma=hp.gamma, lam=hp.td_lambda)
    if learner.config.advantage == "eq25":
        adv = counterfactual_advantage(q, pi, traj.actions)
    elif learner.config.advantage == "eq25_lambda":
        q_tot = vdn_mix(jnp.take_along_axis(q, traj.actions[..., None], -1)[..., 0])
        adv = counterfactual_advantage(q, pi, traj.actions) + (returns - q_tot)[..., None]
    else:
        adv = jnp.broadcast_to((returns - v_tot)[..., None], traj.actions.shape)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    return Targets(returns=jax.lax.stop_gradient(returns), advantages=jax.lax.stop_gradient(adv))


def loss_fn(params, learner: Learner, traj: Trajectory, targets: Targets, hp: HParams):
    """The total loss and its parts on a (minibatch of a) trajectory."""
    cfg = learner.config
    L, c = cfg.env.n_stations, cfg.env.central
    logits, q, enc_out, message = forward_sequence(learner, params, traj)
    q_taken = jnp.take_along_axis(q, traj.actions[..., None], -1)[..., 0]
    l_td = td_loss(vdn_mix(q_taken), targets.returns)
    l_pi, (entropy, approx_kl) = policy_loss(logits, traj.actions, traj.log_probs, targets.advantages,
                                             clip_eps=hp.clip_eps, ent_coef=hp.ent_coef)
    kl_dims = gaussian_kl(enc_out, hp.prior_std)  # [T, N, d]
    vice = jnp.arange(L) != c
    dec_in = jnp.concatenate([jnp.broadcast_to(message[:, :, None, :], message.shape[:2] + (L, cfg.message_dim)),
                              traj.obs.agents, jnp.broadcast_to(station_ids(cfg), message.shape[:2] + (L, L))], -1)
    dec_logits = learner.nets.decoder.apply(params["decoder"], dec_in)
    log_q = jnp.take_along_axis(jax.nn.log_softmax(dec_logits), traj.actions[..., None], -1)[..., 0]
    neg_log_q = -jnp.sum(log_q * vice) / (jnp.sum(vice) * log_q.shape[0] * log_q.shape[1])
    kl = jnp.mean(jnp.sum(kl_dims, -1))
    l_ib = neg_log_q + hp.ib_beta * kl
    if not cfg.comm:
        l_ib = jnp.zeros(())
    total = l_pi + hp.vf_coef * (l_td + hp.ib_lambda * l_ib)
    return total, dict(td_loss=l_td, pg_loss=l_pi, entropy=entropy, approx_kl=approx_kl, ib_loss=l_ib,
                       ib_kl=kl, ib_neg_log_q=neg_log_q, kl_dims=jnp.mean(kl_dims, (0, 1)))


def update_step(learner: Learner, runner: RunnerState, hp: HParams) -> Tuple[RunnerState, Dict[str, Array]]:
    """One update: rollout, targets, then n_epochs x n_minibatches gradient steps."""
    cfg = learner.config
    key, k_roll, k_perm = jax.random.split(runner.key, 3)
    traj = rollout(learner, runner.params, k_roll, n_envs=cfg.n_envs, mode=SAMPLE)
    targets = compute_targets(learner, runner.params, traj, hp)
    opt = make_optimizer(hp)
    mb = cfg.n_envs // cfg.n_minibatches

    def epoch(carry, k):
        params, opt_state = carry
        perm = jax.random.permutation(k, cfg.n_envs).reshape(cfg.n_minibatches, mb)

        def minibatch(carry, idx):
            params, opt_state = carry
            take = lambda x: jnp.take(x, idx, axis=1)
            mtraj, mtargets = shard_episodes((jax.tree.map(take, traj), jax.tree.map(take, targets)),
                                             learner.mesh, axis=1)
            (_, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, learner, mtraj, mtargets, hp)
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), aux

        return jax.lax.scan(minibatch, (params, opt_state), perm)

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
    new = RunnerState(params=params, opt_state=opt_state, key=key, update=runner.update + 1)
    return new, metrics


def init_runner(learner: Learner, key: Array, hp: HParams) -> RunnerState:
    k_params, k_run = jax.random.split(key)
    params = init_params(learner, k_params)
    return RunnerState(params=params, opt_state=make_optimizer(hp).init(params), key=k_run,
                       update=jnp.zeros((), jnp.int32))


def make_chunk(config: TrainConfig, n_updates: int, mesh: Mesh | None = None):
    """A jitted ``chunk(runner, hp) -> (runner, metrics [n_updates])``: a scan over updates
    (episodes split over ``mesh`` if given)."""
    learner = make_learner(config, mesh)

    @jax.jit
    def chunk(runner: RunnerState, hp: HParams):
        return jax.lax.scan(lambda r, _: update_step(learner, r, hp), runner, None, length=n_updates)

    return chunk


def make_train(config: TrainConfig, mesh: Mesh | None = None):
    """Return a pure ``train(key, hparams=HParams()) -> (RunnerState, metrics [n_updates])``
    (episodes split over ``mesh`` if given).

    Jittable and vmappable over keys and hparams:
      >>> train = jax.jit(make_train(PRESETS["smoke"]))
      >>> runner, metrics = train(jax.random.PRNGKey(0), HParams())
      >>> seeds = jax.jit(jax.vmap(make_train(PRESETS["smoke"]), in_axes=(0, None)))
    """
    learner = make_learner(config, mesh)

    def train(key: Array, hparams: HParams = HParams()):
        runner = init_runner(learner, key, hparams)
        return jax.lax.scan(lambda r, _: update_step(learner, r, hparams), runner, None, length=config.n_updates)

    return train


# ---------------------------------------------------------------------------------------
# EVALUATION
# ---------------------------------------------------------------------------------------
def eval_env_params(config: TrainConfig) -> EnvParams:
    """The evaluation worlds: the default world, or (``random_worlds``) held-out random maps
    drawn from ``PRNGKey(eval_seed + 1)`` (training maps come from the runner's key chain)."""
    if config.random_worlds:
        draw = lambda k: World.random(k, n_regions=config.n_regions, random_emitter=config.random_emitter)
        keys = jax.random.split(jax.random.PRNGKey(config.eval_seed + 1), config.eval_episodes)
        return EnvParams(world=jax.vmap(draw)(keys))
    return broadcast_world(World.default(), config.eval_episodes)


def evaluate(config: TrainConfig, params, env_params: EnvParams | None = None,
             key: Array | None = None, mesh: Mesh | None = None) -> Tuple[Trajectory, Trajectory]:
    """Roll out the trained policy (greedy) and the uniform random policy on the fixed
    evaluation starts (key ``eval_seed``, default world, the same starts and noise for both).

    One compiled rollout, mapped over the two modes. The starts' bounds are
    ``traj.prev_bounds[0]``. Returns (greedy trajectory, random trajectory).

    Args:
      env_params: the worlds to evaluate on, one per episode (a leading axis of size
        ``config.eval_episodes`` on every leaf, e.g. held-out ``World.random`` maps);
        default: the default world.
      key: the starts' and noise key; default ``PRNGKey(config.eval_seed)``.
      mesh: split the episodes over these devices.
    """
    return _evaluate(config, mesh, params, env_params, key)  # one positional signature: one compile


@functools.partial(jax.jit, static_argnums=(0, 1))
def _evaluate(config: TrainConfig, mesh: Mesh | None, params, env_params, key):
    learner = make_learner(config, mesh)
    env_params = eval_env_params(config) if env_params is None else env_params
    key = jax.random.PRNGKey(config.eval_seed) if key is None else key
    run = lambda mode: rollout(learner, params, key, n_envs=config.eval_episodes, mode=mode,
                               env_params=env_params)
    both = jax.lax.map(run, jnp.array([GREEDY, RANDOM]))
    return jax.tree.map(lambda x: x[0], both), jax.tree.map(lambda x: x[1], both)


if __name__ == "__main__":
    from dpdjax.cli import train_main
    import sys
    sys.exit(train_main())
