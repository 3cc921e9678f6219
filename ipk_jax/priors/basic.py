"""The basic controller (docs/method.md §5): a rule on (w, l) that only knows each motor's image direction."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np


def _pick_motor(key, column):
    """A random motor among those whose '+' moves the image along this axis (either sign will do,
    since a motor can turn both ways)."""
    usable = column != 0
    logits = jnp.where(usable, 0.0, -jnp.inf)
    index = jax.random.categorical(key, logits)
    return index, jnp.any(usable)


def basic_action_with(table: jax.Array, obs: jax.Array, motors) -> jax.Array:
    """The rule's action with the motor of each image axis given: ``motors[k]`` (an index, traced
    or static, or None where no motor moves the image along axis k).

    Each chosen motor is turned so as to move the target image towards the centre, with magnitudes
    2|w|/(|w|+|l|) and 2|l|/(|w|+|l|) clipped to 1.
    """
    w, l = obs[0], obs[1]
    total = jnp.abs(w) + jnp.abs(l)
    safe_total = jnp.where(total > 0, total, 1.0)
    magnitude = jnp.clip(2.0 * jnp.stack([jnp.abs(w), jnp.abs(l)]) / safe_total, 0.0, 1.0)
    wanted = -jnp.sign(jnp.stack([w, l]))  # move the image towards the centre
    action = jnp.zeros(table.shape[0])
    for axis, motor in enumerate(motors):
        if motor is not None:
            action = action.at[motor].add(wanted[axis] * table[motor, axis] * magnitude[axis])
    return jnp.clip(action, -1.0, 1.0)


def basic_action(table: jax.Array, obs: jax.Array, key: jax.Array) -> jax.Array:
    """Rule-based action from the observation `[w, l, ...]`.

    `table[i, k]` is the sign (+1, -1 or 0) of the image motion along axis k (0: w, 1: l) when
    motor i turns '+'. One motor is picked at random for each axis (:func:`basic_action_with`).
    """
    motors = []
    for axis, axis_key in enumerate(jax.random.split(key, 2)):
        motor, any_usable = _pick_motor(axis_key, table[:, axis])
        # No usable motor: the push is zero whichever index is named.
        motors.append(jnp.where(any_usable, motor, 0))
    return basic_action_with(table, obs, motors)


def motor_choices(table) -> tuple[list[tuple], list[float]]:
    """Every motor choice the rule can make with a static `table` (nested tuples or an array),
    with its probability: one motor per axis, uniform among the motors that move the image along
    it, the axes independent (as :func:`basic_action` draws them)."""
    table = np.asarray(table)
    per_axis = [[i for i in range(table.shape[0]) if table[i, k] != 0] or [None] for k in range(table.shape[1])]
    choices = list(itertools.product(*per_axis))
    probability = [float(np.prod([1.0 / len(options) for options in per_axis]))] * len(choices)
    return choices, probability
