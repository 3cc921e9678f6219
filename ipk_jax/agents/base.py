"""What every algorithm offers, so the jitted simulator loop and the host loop (gymnasium envs, the
real robot) run any of them with the same functions.

An algorithm is a frozen object with pure methods:
  init(key, knobs=None) -> state                       (`knobs`: a `Knobs`, None for its own)
  knobs() -> Knobs                                     (its own settings held as state)
  act(state, obs, key, env_steps) -> (action, extras)  (batched obs, actions in [-1, 1])
  observe(state, transition, key, env_steps) -> (state, metrics)   (store, then learn)
  eval_act(state, obs, key) -> action                  (deterministic; `key` for a random draw
                                                        inside it, e.g. the basic controller's motor)
and optionally: eval_policies (a dict prefix -> eval_act-like function; IPK: the fused controller
and the actor alone), q_value(state, obs, action) (the critics' min, for the over-estimation check),
exploration_steps (env steps left out of the comparison's training return), summary(state)
(per-epoch figures that are state, e.g. the model's loss).
`transition` is a `Transition` of batched arrays; `metrics` holds scalars and an `updated` flag
(1.0 where gradient updates ran), averaged over the steps that updated by `learner_metrics`.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    """One env step (or a batch of them along a leading axis): the replay row of SAC and MBPO, a
    SAC batch, and what an acting step hands to `observe` (with `extras` and `moved_on`)."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    done: jax.Array  # 1.0 where the episode terminated (not where it was truncated)
    extras: Any = None  # what `act` returned beside the action (IPK: the basic and uniform actions)
    moved_on: Any = None  # 1.0 where the target jumped to its next waypoint (the simulator only)

    def row(self) -> "Transition":
        """The five fields a replay buffer stores."""
        return Transition(self.obs, self.action, self.reward, self.next_obs, self.done)

    @classmethod
    def example(cls, obs_size: int, action_size: int) -> "Transition":
        """One zero row, the template of a replay buffer."""
        obs, action, scalar = jnp.zeros(obs_size), jnp.zeros(action_size), jnp.zeros(())
        return cls(obs, action, scalar, obs, scalar)


@struct.dataclass
class Knobs:
    """Settings a run holds as state rather than as static config, so that one compiled program
    runs configurations that differ in them (`ipk_jax.family`): the reward's distance weight (the
    task mode), SAC's target entropy, critic LayerNorm and G (`SACKnobs`), IPK-MBPO's ζ numbers
    and switches (`ZetaParams`), and which algorithm of the comparison the one learner is with
    its model settings (`VariantKnobs`). None where a run has no such part (then its config's value)."""

    distance_weight: Any = None
    sac: Any = None
    zeta: Any = None
    variant: Any = None


def learner_metrics(stacked: dict) -> dict:
    """Per-step learner metrics stacked along axis 0 (`updated` among them), as their means over
    the steps where updates ran (NaN where none did), and `update_steps`, the count of those.
    Jit-compatible; the host loops call it on their steps' metrics stacked with `stack`."""
    stacked = dict(stacked)
    updated = jnp.asarray(stacked.pop("updated"))
    n = jnp.sum(updated)
    out = {"update_steps": n}
    for name, values in stacked.items():
        values = jnp.asarray(values).reshape(updated.shape[0], -1).mean(axis=1)
        out[name] = jnp.where(n > 0, jnp.sum(values * updated) / jnp.maximum(n, 1), jnp.nan)
    return out


def stack(metrics: list[dict]) -> dict:
    """A host loop's per-step metrics, stacked along a leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *metrics)
