"""Parts of a learner applied only to the members of a family program that use them
(`ipk_jax.family`): the program vmaps its members along a named axis, ordered by what they use,
so that the members of each part sit in one static range of that axis, known when the program is
built. A part gathers its range inside the one jit (`jax.lax.all_gather` under `vmap` is the
batch itself, no copy), runs on it alone and scatters its results back; the other members keep
what they had and do none of its work.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

AXIS = "members"
"""The name of a family program's vmapped axis of members."""


@dataclasses.dataclass(frozen=True)
class Slices:
    """Where, in the vmapped width of a family program, the members that use each part sit; each
    range is [lo, hi). Static (hashable): it is part of the compiled learner."""

    width: int
    model: tuple[int, int]
    """The members that train a model (and roll it out)."""
    rollouts: tuple[tuple[int, int, int], ...]
    """(lo, hi, k): members whose model rollouts are k steps long (every k its own range)."""
    rounds: tuple[tuple[int, int], ...]
    """Round g of a step's SAC updates runs for the members of rounds[g] (those with G > g)."""
    prior: tuple[int, int]
    """The members that evaluate the actor alone and the prior besides the executed policy."""
    together: int = 0
    """The model's training runs its epochs batched over its members while more than this many
    still train, then one member after another (`ipk_jax.agents.ensemble.train_many`)."""


def mask_like(inside, new, old):
    """`new` where `inside` (one member's bool), else `old`, leaf by leaf."""
    return jax.tree.map(lambda n, o: jnp.where(inside, n, o), new, old)


def on_slice(bounds: tuple[int, int], fn, *args):
    """`fn` (over a leading axis of members: usually a `jax.vmap`) on the members in `bounds` of the
    `AXIS` vmap this is traced under; `args` are one member's values. Returns this member's share of
    `fn`'s result (a slice member's, to be discarded, for a member outside) and whether it is inside."""
    lo, hi = bounds
    full = jax.lax.all_gather(args, AXIS)  # (width, ...): the batch, unbatched
    out = fn(*jax.tree.map(lambda x: x[lo:hi], full))
    i = jax.lax.axis_index(AXIS)
    j = jnp.clip(i - lo, 0, hi - lo - 1)
    return jax.tree.map(lambda x: x[j], out), (i >= lo) & (i < hi)


def applied(bounds: tuple[int, int], fn, old, *args):
    """`on_slice`, the members outside keeping `old` (which has `fn`'s result's structure)."""
    if bounds[1] <= bounds[0]:
        return old
    new, inside = on_slice(bounds, fn, *args)
    return mask_like(inside, new, old)
