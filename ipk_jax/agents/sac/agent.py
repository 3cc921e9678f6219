"""SAC as an algorithm of the trainer: a replay buffer plus G gradient updates per env step."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from flax import struct

from ipk_jax import replay
from ipk_jax.agents.base import Knobs, Transition
from ipk_jax.agents.sac import equations as sac_lib
from ipk_jax.agents.slices import mask_like, on_slice


@dataclasses.dataclass(frozen=True)
class SACAlgoConfig:
    """SAC's data handling around its networks."""

    replay_capacity: int = 1_000_000
    """Transitions kept in the replay buffer."""
    initial_exploration: int = 600
    """Env steps of uniform random actions before the policy acts."""
    updates_per_step: int | None = None
    """G: SAC gradient updates per env step (per batch of env steps); None takes the algorithm's
    (`ipk_jax.agents.registry.algo_defaults`: 1 for SAC, 5 for MBPO and IPK-MBPO)."""
    learning_starts: int = 600
    """Env steps before the first gradient update."""

    def __post_init__(self):
        if self.replay_capacity < 1:
            raise ValueError(f"sac_algo.replay_capacity must be >= 1, got {self.replay_capacity}")
        if self.updates_per_step is not None and self.updates_per_step < 1:
            raise ValueError(f"sac_algo.updates_per_step must be >= 1 or None, got {self.updates_per_step}")
        for name in ("initial_exploration", "learning_starts"):
            if getattr(self, name) < 0:
                raise ValueError(f"sac_algo.{name} must be >= 0, got {getattr(self, name)}")


def require_resolved(**configs) -> None:
    """ValueError naming every setting of `configs` (section name -> config) still None: the
    algorithms take concrete configs, made by `ipk_jax.agents.registry.resolve`."""
    unset = [
        f"{section}.{name}"
        for section, config in configs.items()
        for name in RESOLVED_FIELDS.get(section, ())
        if getattr(config, name) is None
    ]
    if unset:
        raise ValueError(
            f"{', '.join(unset)} unset: build the algorithm from a command resolved by "
            f"ipk_jax.agents.registry.resolve (or make_algo), which fills the algorithm's defaults"
        )


# The settings whose None means "the algorithm's default" (`ipk_jax.agents.registry.algo_defaults`).
RESOLVED_FIELDS = {
    "sac": ("target_entropy", "critic_layer_norm"),
    "sac_algo": ("updates_per_step",),
    "mbpo": ("rollout_length", "real_ratio", "epoch_length"),
    "ipk": ("action_scale", "motor_travel"),
}


@struct.dataclass
class SACAlgoState:
    sac: sac_lib.SACState
    buffer: replay.ReplayBuffer


def mean_metrics(metrics: dict, masked: bool = False) -> dict:
    """Average the (G,)-stacked metrics of one `update_many` (masked: over the updates that ran)."""
    return jax.tree.map(jnp.nanmean if masked else jnp.mean, metrics)


@dataclasses.dataclass(frozen=True)
class SACAlgo:
    sac_config: sac_lib.SACConfig
    config: SACAlgoConfig
    obs_size: int
    action_size: int
    masked_updates: bool = False
    """Run G = config.updates_per_step updates per step but let each state's own
    `SACKnobs.updates_per_step` (<= G) count (`ipk_jax.family`)."""

    def __post_init__(self):
        require_resolved(sac=self.sac_config, sac_algo=self.config)

    @property
    def exploration_steps(self) -> int:
        """Env steps of uniform actions first (left out of the comparison's returns)."""
        return self.config.initial_exploration

    @functools.cached_property  # built once: a frozen dataclass keeps it in its __dict__
    def sac(self) -> sac_lib.SAC:
        return sac_lib.SAC(self.sac_config, self.obs_size, self.action_size)

    def init(self, key: jax.Array, knobs: Knobs | None = None) -> SACAlgoState:
        buffer = replay.init(Transition.example(self.obs_size, self.action_size), self.config.replay_capacity)
        return SACAlgoState(sac=self.init_sac(key, knobs), buffer=buffer)

    def knobs(self) -> Knobs:
        """This SAC's own settings held as state: target entropy, critic LayerNorm, G."""
        return Knobs(sac=sac_lib.SACKnobs.of(self.sac, self.config.updates_per_step))

    def init_sac(self, key: jax.Array, knobs: Knobs | None = None) -> sac_lib.SACState:
        """Fresh SAC state with `knobs.sac` (None: this SAC's own)."""
        state = sac_lib.init(self.sac, key, self.config.updates_per_step)
        return state if knobs is None or knobs.sac is None else state.replace(knobs=knobs.sac)

    def act(self, state: SACAlgoState, obs: jax.Array, key: jax.Array, env_steps):
        explore_key, policy_key = jax.random.split(key)
        uniform = jax.random.uniform(explore_key, obs.shape[:-1] + (self.action_size,), minval=-1.0, maxval=1.0)
        policy, _, _ = sac_lib.sample_action(self.sac, state.sac.actor_params, obs, policy_key)
        return jnp.where(env_steps < self.config.initial_exploration, uniform, policy), {}

    def eval_act(self, state: SACAlgoState, obs: jax.Array, key: jax.Array) -> jax.Array:
        return sac_lib.deterministic_action(self.sac, state.sac.actor_params, obs)

    def q_value(self, state, obs: jax.Array, action: jax.Array) -> jax.Array:
        """min_i Q_i(s, a) of the critics (for the evaluation's over-estimation check)."""
        return jnp.min(sac_lib.q_values(self.sac, state.sac.critic_params, state.sac.knobs, obs, action), axis=0)

    def learn(self, sac_state, sample_fn, key, ready, penalty=None, compiled: bool = True):
        """G updates when `ready`, else nothing; returns the state and the mean metrics. With
        `compiled` False the updates are not part of the program at all (never ready)."""

        def run(s):
            s, metrics = sac_lib.update_many(
                self.sac, s, sample_fn, key, self.config.updates_per_step, penalty, self.masked_updates
            )
            return s, mean_metrics(metrics, self.masked_updates)

        def skip(s):
            shapes = jax.eval_shape(run, s)[1]
            return s, jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

        if not compiled:
            sac_state, metrics = skip(sac_state)
            return sac_state, dict(metrics, updated=jnp.float32(0.0))
        sac_state, metrics = jax.lax.cond(ready, run, skip, sac_state)
        return sac_state, dict(metrics, updated=ready.astype(jnp.float32))

    def learn_in_rounds(self, sac_state, sample_fn, key, ready, penalty_of, penalty_data, rounds):
        """`learn` in a family program (`ipk_jax.agents.slices`): update g of the step runs only for
        the members in rounds[g] (those with G > g), each where it is `ready` and g < its own G, so
        that a member's updates are those of its own run (update i draws from `fold_in(key, i)`, as
        `update_many` draws it). Consecutive rounds of one range run in one gather. `penalty_of`
        builds the member's `PolicyPenalty` from its `penalty_data`."""
        keys = [jax.random.split(jax.random.fold_in(key, g)) for g in range(len(rounds))]
        with jax.named_scope("sample"):  # every round's batch, per member: sampling is cheap beside an update
            batches = [sample_fn(k[0]) for k in keys]
        nan = jnp.float32(jnp.nan)

        def updates(first: int, count: int):  # one member's rounds first .. first + count - 1, as a scan
            def run(s, batches, update_keys, data, ready):
                def body(s, xs):
                    g, batch, k = xs
                    new, m = sac_lib.update(self.sac, s, batch, k, penalty_of(data))
                    active = ready & (g < s.knobs.updates_per_step)
                    return mask_like(active, new, s), jax.tree.map(lambda x: jnp.where(active, x, nan), m)

                stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *batches)
                return jax.lax.scan(body, s, (first + jnp.arange(count), stacked, jnp.stack(update_keys)))

            return jax.vmap(run)

        metrics, g = [], 0
        while g < len(rounds):  # runs of rounds over one range
            count = next((n for n in range(1, len(rounds) - g) if rounds[g + n] != rounds[g]), len(rounds) - g)
            (new, out), inside = on_slice(
                rounds[g],
                updates(g, count),
                sac_state,
                batches[g : g + count],
                [k[1] for k in keys[g : g + count]],
                penalty_data,
                ready,
            )
            sac_state = mask_like(inside, new, sac_state)
            metrics.append(jax.tree.map(lambda x: jnp.where(inside, x, nan), out))  # (count,) each
            g += count
        mean = mean_metrics(jax.tree.map(lambda *xs: jnp.concatenate(xs), *metrics), masked=True)
        mean = jax.tree.map(lambda x: jnp.where(ready, x, jnp.zeros_like(x)), mean)  # `learn`'s idle zeros
        return sac_state, dict(mean, updated=ready.astype(jnp.float32))

    def observe(self, state: SACAlgoState, transition: Transition, key: jax.Array, env_steps):
        buffer = replay.insert(state.buffer, transition.row())
        batch = self.sac_config.batch_size
        ready = (buffer.size >= batch) & (env_steps >= self.config.learning_starts)
        sac_state, metrics = self.learn(state.sac, lambda k: replay.sample(buffer, k, batch), key, ready)
        return SACAlgoState(sac=sac_state, buffer=buffer), metrics
