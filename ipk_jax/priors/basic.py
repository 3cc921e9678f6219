"""The basic controller (SPEC §5): a rule on (w, l) that only knows each motor's image direction."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def _pick_motor(key, column):
    """A random motor among those whose '+' moves the image along this axis (either sign will do,
    since a motor can turn both ways)."""
    usable = column != 0
    logits = jnp.where(usable, 0.0, -jnp.inf)
    index = jax.random.categorical(key, logits)
    return index, jnp.any(usable)


def basic_action(table: jax.Array, obs: jax.Array, key: jax.Array) -> jax.Array:
    """Rule-based action from the observation `[w, l, ...]`.

    `table[i, k]` is the sign (+1, -1 or 0) of the image motion along axis k (0: w, 1: l) when
    motor i turns '+'. One motor is picked at random for each axis and turned so as to move the
    target image towards the centre, with magnitudes 2|w|/(|w|+|l|) and 2|l|/(|w|+|l|) clipped to 1.
    """
    w, l = obs[0], obs[1]
    total = jnp.abs(w) + jnp.abs(l)
    safe_total = jnp.where(total > 0, total, 1.0)
    magnitude = jnp.clip(2.0 * jnp.stack([jnp.abs(w), jnp.abs(l)]) / safe_total, 0.0, 1.0)
    wanted = -jnp.sign(jnp.stack([w, l]))  # move the image towards the centre
    action = jnp.zeros(table.shape[0])
    for axis, axis_key in enumerate(jax.random.split(key, 2)):
        motor, any_usable = _pick_motor(axis_key, table[:, axis])
        push = jnp.where(any_usable, wanted[axis] * table[motor, axis] * magnitude[axis], 0.0)
        action = action.at[motor].add(push)
    return jnp.clip(action, -1.0, 1.0)
