"""MBPO model rollouts: k-step branches from real start states through the learned ensemble.

Shapes must be static, so MBPO's growing rollout length is done by masking: always roll the
static ``length`` (the schedule's maximum) and mark steps at or beyond the current length
(:func:`rollout_length`, may be traced) as invalid in the returned ``valid`` mask. Rows after
a predicted termination are invalid too (MBPO stops those branches). The caller inserts only
the valid rows, e.g. with :func:`ipk_jax.replay.insert_valid`, which scatters them contiguously into a ring
buffer (invalid rows are dropped, ``size`` / ``insert_pos`` advance by the valid count).
"""

from __future__ import annotations

from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp

from ipk_jax.agents import ensemble
from ipk_jax.agents.ensemble import EnsembleConfig, EnsembleState

PyTree = Any
PolicyFn = Callable[[jax.Array, jax.Array], jax.Array]
TerminationFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


def rollout_length(schedule: Sequence[float], epoch) -> jax.Array:
    """MBPO's linear schedule ``(min_epoch, max_epoch, min_length, max_length)`` → length.

    ``min_length`` up to ``min_epoch``, then linear, ``max_length`` from ``max_epoch`` on,
    truncated to an int (MBPO's ``int(y)``). ``epoch`` may be traced; returns int32.
    """
    if len(schedule) != 4:
        raise ValueError(f"rollout schedule must be (min_epoch, max_epoch, min_length, max_length), got {schedule!r}")
    min_epoch, max_epoch, min_length, max_length = (float(v) for v in schedule)
    if max_epoch <= min_epoch:
        frac = jnp.where(jnp.asarray(epoch, jnp.float32) <= min_epoch, 0.0, 1.0)
    else:
        frac = jnp.clip((jnp.asarray(epoch, jnp.float32) - min_epoch) / (max_epoch - min_epoch), 0.0, 1.0)
    return jnp.floor(min_length + frac * (max_length - min_length)).astype(jnp.int32)


def rollout(
    config: EnsembleConfig,
    ens_state: EnsembleState,
    policy_fn: PolicyFn,
    start_obs: jax.Array,
    key: jax.Array,
    length: int = 20,
    termination_fn: Optional[TerminationFn] = None,
    valid_length: Optional[jax.Array] = None,
) -> dict[str, jax.Array]:
    """``length`` (static) model steps from a batch of start states (B, obs).

    Each step: ``action = policy_fn(obs, key)`` for the whole batch, then one
    :func:`ensemble.predict` with a fresh random elite per row. Returns a dict with leading
    axis ``length * B`` in step-major order (rows ``t*B .. (t+1)*B - 1`` are step ``t``):
    ``obs``, ``action``, ``reward`` (L*B,), ``next_obs``, ``done`` (float32; 0 unless
    ``termination_fn(obs, action, next_obs)`` says so), ``valid`` (bool: step < ``valid_length``
    (default ``length``, may be traced) and the branch not terminated at an earlier step),
    ``member`` (int32, the ensemble member used), ``elite_spread`` (the elites' disagreement,
    `ensemble.predict`).
    """
    if not isinstance(length, int) or isinstance(length, bool) or length <= 0:
        raise ValueError(f"rollout length must be a static int > 0, got {length!r}")
    start_obs = jnp.asarray(start_obs, jnp.float32)
    batch = start_obs.shape[0]
    limit = jnp.asarray(length if valid_length is None else valid_length, jnp.int32)

    def step(carry, t):
        obs, alive, key = carry
        key, policy_key, model_key = jax.random.split(key, 3)
        action = jnp.asarray(policy_fn(obs, policy_key), jnp.float32)
        next_obs, reward, info = ensemble.predict(config, ens_state, obs, action, model_key)
        if termination_fn is None:
            done = jnp.zeros((batch,), bool)
        else:
            done = jnp.asarray(termination_fn(obs, action, next_obs), bool).reshape((batch,))
        valid = alive & (t < limit)
        out = {
            "obs": obs,
            "action": action,
            "reward": reward,
            "next_obs": next_obs,
            "done": done.astype(jnp.float32),
            "valid": valid,
            "member": info["member"],
            "elite_spread": info["elite_spread"],
        }
        return (next_obs, alive & ~done, key), out

    carry = (start_obs, jnp.ones((batch,), bool), key)
    _, out = jax.lax.scan(step, carry, jnp.arange(length, dtype=jnp.int32))
    return jax.tree_util.tree_map(lambda x: x.reshape((length * batch,) + x.shape[2:]), out)
