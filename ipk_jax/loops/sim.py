"""Training on the simulated robot, end to end in JAX.

One epoch is a `lax.scan` over env steps: act in a batch of MJX envs, store the transitions and
learn (the algorithm's `observe`, e.g. G SAC updates). `init(key)` and `epoch(state)` are pure, so
`jax.vmap` runs several seeds or hyperparameters at once; the host loops over epochs for logging,
evaluation and checkpoints. A run's epoch is dispatched in parts (`PartedEpoch`), so that a stop
signal is acted on between two, and gives what one call gives, bit for bit.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from ipk_jax.agents.base import Knobs, Transition, learner_metrics
from ipk_jax.envs import ContinuumEnv, EnvState
from ipk_jax.stops import current, seconds_left, stop_point


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Length and shape of a training run."""

    epochs: int = 10
    """Training epochs."""
    steps_per_epoch: int = 1000
    """Env steps per epoch, over all parallel envs."""
    num_envs: int = 1
    """Parallel simulated robots (steps_per_epoch must be a multiple)."""
    eval_episodes: int = 4
    """Deterministic evaluation episodes after each epoch (0: none)."""

    def __post_init__(self):
        for name in ("epochs", "steps_per_epoch", "num_envs"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name} must be >= 1, got {getattr(self, name)}")
        if self.eval_episodes < 0:
            raise ValueError(f"train.eval_episodes must be >= 0, got {self.eval_episodes}")
        if self.steps_per_epoch % self.num_envs:
            raise ValueError(
                f"train.steps_per_epoch={self.steps_per_epoch} must be a multiple of train.num_envs={self.num_envs}"
            )


@struct.dataclass
class TrainState:
    agent: Any
    env_state: EnvState  # batched over num_envs
    key: jax.Array
    env_steps: jax.Array  # int32, all envs together
    epoch: jax.Array  # int32, epochs completed
    episode_return: jax.Array  # (num_envs,) return of the running episodes
    episode_length: jax.Array  # (num_envs,) int32
    episode_start: jax.Array  # (num_envs,) int32, env_steps when each running episode began


@dataclasses.dataclass(frozen=True)
class Trainer:
    env: ContinuumEnv
    algo: Any
    config: TrainConfig

    def init(self, key: jax.Array, knobs: Knobs | None = None) -> TrainState:
        """A fresh run. `knobs` are the settings held as state (`ipk_jax.agents.base.Knobs`: e.g.
        IPK's D0 and ζ, the reward's distance weight), which sweeps and family programs vmap over;
        None, or a None part, takes the configs' values."""
        agent_key, env_key, key = jax.random.split(key, 3)
        n = self.config.num_envs
        env_state = jax.vmap(self._reset)(jax.random.split(env_key, n))
        if knobs is not None and knobs.distance_weight is not None:
            env_state = env_state.replace(distance_weight=jnp.broadcast_to(knobs.distance_weight, (n,)))
        return TrainState(
            agent=self.algo.init(agent_key, knobs),
            env_state=env_state,
            key=key,
            env_steps=jnp.int32(0),
            epoch=jnp.int32(0),
            episode_return=jnp.zeros(n),
            episode_length=jnp.zeros(n, jnp.int32),
            episode_start=jnp.zeros(n, jnp.int32),
        )

    @property
    def _step(self):
        """The env's jitted step where it has one (the simulator's): the epoch's `step_autoreset` and
        the evaluation then share one trace of it."""
        return getattr(self.env, "jit_step", self.env.step)

    @property
    def _reset(self):
        return getattr(self.env, "jit_reset", self.env.reset)

    def knobs(self) -> Knobs:
        """This run's own settings held as state (the algorithm's and the reward's distance weight)."""
        return self.algo.knobs().replace(distance_weight=jnp.float32(self.env.config.distance_weight))

    def _env_step(self, ts: TrainState, _):
        key, act_key, learn_key = jax.random.split(ts.key, 3)
        obs = ts.env_state.obs
        # named scopes label the profile's kernels by part (benchmarks/paper_profile.py)
        with jax.named_scope("act"):
            action, extras = self.algo.act(ts.agent, obs, act_key, ts.env_steps)
        with jax.named_scope("env"):
            env_state, _, reward, terminated, truncated, info = jax.vmap(self.env.step_autoreset)(ts.env_state, action)
        transition = Transition(
            obs=obs,
            action=action,
            reward=reward,
            next_obs=info["final_obs"],
            done=terminated.astype(jnp.float32),
            extras=extras,
            moved_on=info["moved_on"].astype(jnp.float32),
        )
        env_steps = ts.env_steps + self.config.num_envs
        with jax.named_scope("observe"):
            agent, metrics = self.algo.observe(ts.agent, transition, learn_key, env_steps)
        done = terminated | truncated
        episode_return = ts.episode_return + reward
        episode_length = ts.episode_length + 1
        # Episodes begun during the initial exploration are left out of the training return, as
        # the paper's comparison leaves the exploration steps out.
        counted = done & (ts.episode_start >= getattr(self.algo, "exploration_steps", 0))
        out = {
            "done": done,
            "counted": counted,
            "counted_return": jnp.where(counted, episode_return, 0.0),
            "counted_length": jnp.where(counted, episode_length, 0),
            "return": jnp.where(done, episode_return, 0.0),
            "length": jnp.where(done, episode_length, 0),
            "reward": reward,
            "waypoints": jnp.where(done, info["waypoint"], 0),
            "agent": metrics,
        }
        ts = ts.replace(
            agent=agent,
            env_state=env_state,
            key=key,
            env_steps=env_steps,
            episode_return=jnp.where(done, 0.0, episode_return),
            episode_length=jnp.where(done, 0, episode_length),
            episode_start=jnp.where(done, env_steps, ts.episode_start),
        )
        return ts, out

    @property
    def epoch_length(self) -> int:
        """Scan steps (of all envs at once) in an epoch."""
        return self.config.steps_per_epoch // self.config.num_envs

    def epoch(self, ts: TrainState) -> tuple[TrainState, dict]:
        """One epoch of `steps_per_epoch` env steps; returns the new state and epoch metrics."""
        return self.epoch_end(*self.epoch_part(ts, self.epoch_length))

    def epoch_part(self, ts: TrainState, length: int) -> tuple[TrainState, dict]:
        """`length` steps of an epoch: the state after them and each step's record, which
        `epoch_end` (given every step's, in order) turns into the epoch's metrics."""
        return jax.lax.scan(self._env_step, ts, None, length=length)

    def epoch_end(self, ts: TrainState, out: dict) -> tuple[TrainState, dict]:
        """The epoch's metrics from its steps' records `out`; the epoch counted."""
        episodes = jnp.sum(out["done"])
        counted = jnp.sum(out["counted"])
        nan = jnp.float32(jnp.nan)

        def mean_over(total, n):
            return jnp.where(n > 0, total / jnp.maximum(n, 1), nan)

        metrics = {
            "epoch": ts.epoch + 1,
            "env_steps": ts.env_steps,
            "episodes": episodes,
            "train_return": mean_over(jnp.sum(out["counted_return"]), counted),
            "train_task_length": mean_over(jnp.sum(out["counted_length"]), counted),
            "train_episodes_counted": counted,
            "train_return_all": mean_over(jnp.sum(out["return"]), episodes),
            "train_waypoints": mean_over(jnp.sum(out["waypoints"]), episodes),
            "mean_reward": jnp.mean(out["reward"]),
        }
        metrics.update(learner_metrics(out["agent"]))
        if hasattr(self.algo, "summary"):  # state-like figures (model loss, elites, ...)
            metrics.update(self.algo.summary(ts.agent))
        return ts.replace(epoch=ts.epoch + 1), metrics

    def batched_epoch(self, ts: TrainState) -> tuple[TrainState, dict]:
        """`epoch` over a leading batch of runs (seeds, sweep points) that step in lockstep.

        A plain `jax.vmap(epoch)` batches the step counter too, and under `vmap` a `lax.cond` on a
        batched predicate becomes a select that runs both branches: model training, rollouts and
        the accuracy estimate would then run at every env step of every run. All runs of a batch
        share `env_steps` and `epoch` (same schedule), so they are passed unbatched; conditions on
        the step count stay real branches. Results equal a plain vmap's.
        """

        def one(run: TrainState, env_steps, epoch):
            return self.epoch(run.replace(env_steps=env_steps, epoch=epoch))

        return jax.vmap(one, in_axes=(0, None, None))(ts, ts.env_steps[0], ts.epoch[0])

    def evaluate(self, ts: TrainState, key: jax.Array) -> dict:
        """Deterministic policies on `eval_episodes` fresh envs, one full episode each.

        Every policy of the algorithm's `eval_policies` (IPK: the fused controller, the actor alone
        and the prior as executed) runs from the same start states; a random draw inside a
        deterministic policy (the basic controller's motor choice) gets a fresh key per episode and
        step. Each episode ends one of three ways: the route completed (its last waypoint
        centred), the target lost (out of view, behind the camera, or a non-finite state), or the
        time out at env.task_length; `eval_completion_rate`, `eval_lost_rate` and
        `eval_timeout_rate` are their shares, `eval_waypoints` the mean number of waypoints centred
        and `eval_episode_returns` every episode's return (space-separated). Where the algorithm has
        critics, `eval_q0` is min_i Q_i at each episode's first state and action and
        `eval_mc_return0` the discounted return that followed, so over-estimation shows. The
        policies' episodes step as one batch, so the program holds one env step, not one a policy.
        """
        n = self.config.eval_episodes
        reset_key, policy_key = jax.random.split(key)
        starts = jax.vmap(self._reset)(jax.random.split(reset_key, n))
        # the run's reward (its mode), which a family program holds as state
        starts = starts.replace(distance_weight=jnp.broadcast_to(ts.env_state.distance_weight[0], (n,)))
        policies = getattr(self.algo, "eval_policies", {"": self.algo.eval_act})
        gamma = self.algo.sac_config.gamma if hasattr(self.algo, "q_value") else 1.0
        keys = [jax.random.fold_in(policy_key, index) for index in range(len(policies))]
        with jax.named_scope("evaluate"):
            out = self._eval_episodes(ts, starts, list(policies.values()), keys, gamma)
        metrics = {}
        for index, prefix in enumerate(policies):
            ret = out["return"][index]
            metrics.update(
                {
                    f"eval_{prefix}return": jnp.mean(ret),
                    f"eval_{prefix}return_std": jnp.std(ret),
                    f"eval_{prefix}task_length": jnp.mean(out["length"][index]),
                    f"eval_{prefix}waypoints": jnp.mean(out["waypoints"][index]),
                    f"eval_{prefix}completion_rate": jnp.mean(out["completed"][index]),
                    f"eval_{prefix}lost_rate": jnp.mean(out["lost"][index]),
                    f"eval_{prefix}timeout_rate": jnp.mean(~(out["completed"][index] | out["lost"][index])),
                    f"eval_{prefix}episode_returns": ret,
                }
            )
            if "q0" in out:
                metrics[f"eval_{prefix}q0"] = jnp.mean(out["q0"][index])
                metrics[f"eval_{prefix}mc_return0"] = jnp.mean(out["discounted"][index])
        return metrics

    def _eval_episodes(self, ts: TrainState, starts, policies: list, keys: list, gamma) -> dict:
        """Episodes of every policy from the same `starts` (n envs), stepped as one batch of
        len(policies) x n; returns each episode's return, length, waypoints centred, whether it
        completed the route or lost the target, its discounted return and (with critics) Q at the
        start, each (len(policies), n)."""
        p, n = len(policies), starts.obs.shape[0]
        episode_keys = [jax.random.split(k, n) for k in keys]

        def act(obs, t):  # obs: (p * n, obs_size), policy i's episodes in rows i*n .. (i+1)*n
            actions = []
            for i, policy in enumerate(policies):
                step_keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(episode_keys[i], t)
                # One key per episode: the policy sees a batch of one row per call.
                actions.append(
                    jax.vmap(lambda o, k: policy(ts.agent, o[None], k)[0])(obs[i * n : (i + 1) * n], step_keys)
                )
            return jnp.concatenate(actions)

        states = jax.tree.map(lambda x: jnp.concatenate([x] * p), starts)
        first_action = act(states.obs, 0)

        def body(carry, t):
            states, alive, tally = carry
            action = act(states.obs, t)
            states, _, reward, terminated, truncated, info = jax.vmap(self._step)(states, action)
            finished = alive & info["finished"]
            tally = {
                "return": tally["return"] + jnp.where(alive, reward, 0.0),
                "discounted": tally["discounted"] + jnp.where(alive, gamma**t * reward, 0.0),
                "length": tally["length"] + alive,
                "waypoints": tally["waypoints"] + (alive & info["centred"]) + finished,
                "completed": tally["completed"] | finished,
                "lost": tally["lost"] | (alive & terminated & ~info["finished"]),
            }
            return (states, alive & ~(terminated | truncated), tally), None

        zeros, never = jnp.zeros(p * n), jnp.zeros(p * n, bool)
        tally = {
            "return": zeros,
            "discounted": zeros,
            "length": jnp.zeros(p * n, jnp.int32),
            "waypoints": jnp.zeros(p * n, jnp.int32),
            "completed": never,
            "lost": never,
        }
        steps = jnp.arange(self.env.config.task_length)
        (_, _, tally), _ = jax.lax.scan(body, (states, jnp.ones(p * n, bool), tally), steps)
        out = {k: v.reshape(p, n) for k, v in tally.items()}
        if hasattr(self.algo, "q_value"):
            out["q0"] = self.algo.q_value(ts.agent, states.obs, first_action).reshape(p, n)
        return out


STOP_EVERY = 25  # scan steps (~3 s of the default IPK run on a small CPU) between an epoch's stop points


def part_length(length: int, most: int = STOP_EVERY) -> int:
    """The largest divisor of `length` from 2 to `most` (the parts are equal: one program), else
    `length` (XLA compiles a loop of one step away, and its results with it differently)."""
    return max((d for d in range(2, min(length, most) + 1) if length % d == 0), default=length)


class PartedEpoch:
    """A run's epoch (`trainer.epoch`), dispatched in equal parts of `part_length` scan steps with a
    stop point between two (`ipk_jax.stops.stop_point`): a stop signal ends the epoch under way
    within a part's time, not an epoch's (the epoch is then dropped). The state and metrics are
    those of one call of the same program over the whole epoch, bit for bit, however many parts
    (`jax.jit(trainer.epoch)`, which XLA compiles as one program with its metrics, differs from
    both in the last bits). Each part's state is donated (the replay buffer is updated in place);
    the epoch's first state is copied once, as one call copies it."""

    def __init__(self, trainer: Trainer, most: int = STOP_EVERY):
        length = trainer.epoch_length
        self.part = part_length(length, most)
        self.parts = length // self.part
        self._copy = jax.jit(lambda ts: jax.tree.map(jnp.copy, ts))
        self._part = jax.jit(functools.partial(trainer.epoch_part, length=self.part), donate_argnums=0)
        self._end = jax.jit(trainer.epoch_end, donate_argnums=0)
        self.part_seconds: float | None = None  # the last part's, for what a stop signal's line says

    def _expect(self, stops, started: float) -> None:
        if stops is None:
            return
        if self.part_seconds is None:
            stops.expect(lambda: "the epoch under way is dropped once its first part (compiling) ends")
        else:
            at = started + self.part_seconds
            stops.expect(lambda: f"the epoch under way ends in {seconds_left(at)} and is dropped")

    def __call__(self, ts: TrainState) -> tuple[TrainState, dict]:
        stops = current()
        ts, outs = self._copy(ts), []
        for index in range(self.parts):
            if index:
                stop_point()
            started = time.perf_counter()
            self._expect(stops, started)
            ts, out = self._part(ts)
            jax.block_until_ready(ts.env_steps)  # the part has run: the next stop point comes after it
            self.part_seconds = time.perf_counter() - started
            outs.append(out)
        # the steps' records joined outside the end's program, which so sees one part's shapes
        out = outs[0] if len(outs) == 1 else jax.tree.map(lambda *xs: jnp.concatenate(xs), *outs)
        return self._end(ts, out)
