"""One compiled program per algorithm family: many runs (variants x task modes x seeds) vmapped
through one trainer, what differs between them held as state (`ipk_jax.agents.base.Knobs`).

What may differ inside one program, as traced data:
- the seed (each member's key is `jax.random.key(seed)`, as `train sim --run.seed` draws it);
- the task mode: the reward's distance weight (`EnvState.distance_weight`);
- SAC's target entropy;
- critic LayerNorm: the program's critics have LayerNorm layers if any member's has, switched off
  (`jnp.where`) for the members whose config has none; their unused LayerNorm parameters get zero
  gradients and never change;
- G, SAC updates per env step: the program runs the largest G and masks the updates past each
  member's own (`sac.update_many(masked=True)`; update i draws from `fold_in(key, i)`, so the first
  g updates are a G = g run's);
- IPK-MBPO's kl_mode, the fixed ζ rule beside the family's other rule, ζ_fixed, D0, ζ's step size
  and start (`ZetaParams`).

Everything else stays static and splits the runs into programs (`group`), because it sets shapes or
the structure of the computation: the algorithm (its state's pytree), network widths and batch size,
buffer capacities, MBPO's rollout length k (the model buffer's size and the rollout scan's length)
and real ratio (the split of every batch's rows), the dual and tanh ζ rules against each other, the
epoch's and the evaluation's lengths, the env's physics.

A member's results equal its own run's (`Trainer` of `make_algo(member.cmd)`, what
`python -m ipk_jax.train sim` with the same flags trains) up to float reassociation in batched
kernels: tests/test_family.py checks it configuration by configuration.
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp

from ipk_jax.agents.base import Knobs
from ipk_jax.agents.registry import make_algo, resolve
from ipk_jax.commands import RunConfig, SimCommand
from ipk_jax.loops.sim import Trainer

# The dotted command fields a family program holds as state (see the module docstring).
TRACED = (
    "sac.target_entropy",
    "sac.critic_layer_norm",
    "sac_algo.updates_per_step",
    "ipk.kl_mode",
    "ipk.zeta.d0",
    "ipk.zeta.zeta_lr",
    "ipk.zeta.zeta_init",
    "ipk.zeta.zeta_fixed",
)


def with_overrides(obj, overrides: dict):
    """`obj` (nested frozen dataclasses) with dotted fields replaced."""
    for dotted, value in overrides.items():
        head, _, rest = dotted.partition(".")
        part = with_overrides(getattr(obj, head), {rest: value}) if rest else value
        obj = dataclasses.replace(obj, **{head: part})
    return obj


@dataclasses.dataclass(frozen=True)
class Member:
    """One run of a family program: a variant's command in one mode with one seed."""

    variant: str
    cmd: SimCommand  # the run's command (its env.mode is the member's mode)
    seed: int

    @property
    def mode(self) -> str:
        return self.cmd.env.mode


def static_part(cmd: SimCommand) -> SimCommand:
    """`cmd` with the traced fields, the mode, the ζ rule and the run settings blanked: two runs
    whose static parts are equal can share a program (up to the ζ rule, see `group`)."""
    cmd = resolve(cmd)
    blank = {field: None for field in TRACED if field.startswith(("sac", "ipk"))}
    blank["ipk.kl_mode"] = "update"
    for field in ("ipk.zeta.d0", "ipk.zeta.zeta_lr", "ipk.zeta.zeta_init", "ipk.zeta.zeta_fixed"):
        blank[field] = getattr(SimCommand().ipk.zeta, field.rsplit(".", 1)[1])
    blank.update(
        {"ipk.zeta.zeta_rule": "dual", "env.mode": "tracking", "env.reward.distance_weight": None, "run": RunConfig()}
    )
    return with_overrides(cmd, blank)


def group(members: list[Member]) -> list[list[Member]]:
    """The members split into programs: equal static parts and one ζ rule besides fixed (a fixed-ζ
    member joins the first program of its static part). Order of first appearance is kept."""
    groups: dict[tuple, list[Member]] = {}
    rules: dict[SimCommand, str] = {}
    for m in members:
        rule = m.cmd.ipk.zeta.zeta_rule
        if rule != "fixed":
            rules.setdefault(static_part(m.cmd), rule)
    for m in members:
        base = static_part(m.cmd)
        rule = m.cmd.ipk.zeta.zeta_rule if m.cmd.ipk.zeta.zeta_rule != "fixed" else rules.get(base, "fixed")
        groups.setdefault((base, rule), []).append(m)
    return list(groups.values())


@dataclasses.dataclass
class Program:
    """A family program: its members, the trainer they share, their stacked keys and knobs, and
    the jitted (or, after `compile_all`, compiled) init / epoch / evaluate."""

    name: str
    members: list[Member]
    trainer: Trainer
    keys: jax.Array  # (members,) PRNG keys
    knobs: Knobs  # stacked along (members,)
    masked_updates: bool
    init: Any = None  # (keys, knobs) -> state
    epoch: Any = None  # state -> (state, metrics); donates its argument
    evaluate: Any = None  # (state, keys) -> metrics

    def eval_keys(self, epoch_index: int) -> jax.Array:
        """Each member's evaluation key after epoch `epoch_index` (0-based), as `train sim` draws
        it: the same routes for every variant of a seed."""
        from ipk_jax.experiment import eval_key

        return jnp.stack([eval_key(m.seed, epoch_index) for m in self.members])


def own_trainer(member: Member, env, table) -> Trainer:
    """The trainer of the member's own run (what `train sim` builds from its command)."""
    return Trainer(env, make_algo(member.cmd, env.obs_size, env.action_size, table), member.cmd.train)


def build(members: list[Member], table, env, name: str) -> Program:
    """One program for `members` (one group of `group`) on `env` (whose reward's distance weight
    the members' knobs replace)."""
    first = members[0].cmd
    owns = [make_algo(m.cmd, env.obs_size, env.action_size, table) for m in members]
    knobs = [
        own.knobs().replace(distance_weight=jnp.float32(m.cmd.env.distance_weight)) for own, m in zip(owns, members)
    ]
    template = first
    masked = False
    if knobs[0].sac is not None:  # the learners: the largest G, LayerNorm layers if any member has them
        gs = [int(k.sac.updates_per_step) for k in knobs]
        masked = len(set(gs)) > 1
        template = with_overrides(
            template,
            {
                "sac_algo.updates_per_step": max(gs),
                "sac.critic_layer_norm": any(bool(k.sac.critic_layer_norm) for k in knobs),
            },
        )
    if knobs[0].zeta is not None:
        rules = {m.cmd.ipk.zeta.zeta_rule for m in members} - {"fixed"}
        template = with_overrides(template, {"ipk.zeta.zeta_rule": rules.pop() if rules else "fixed"})
    for m in members[1:]:
        if static_part(m.cmd) != static_part(first):
            raise ValueError(
                f"{m.variant} ({m.mode}) and {members[0].variant} differ in a static setting; "
                f"group the members with ipk_jax.family.group first"
            )
    trainer = Trainer(
        env, make_algo(template, env.obs_size, env.action_size, table, masked_updates=masked), first.train
    )
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *knobs)
    keys = jnp.stack([jax.random.key(m.seed) for m in members])
    return Program(name, members, trainer, keys, stacked, masked)


def compile_all(programs: list[Program], threads: int | None = None) -> dict[str, float]:
    """Compile every program's init, epoch and evaluate ahead of time, the programs side by side
    in threads (XLA compiles outside the GIL); returns each program's compile seconds."""
    import time

    def one(p: Program) -> float:
        t0 = time.perf_counter()
        init = jax.jit(jax.vmap(p.trainer.init)).lower(p.keys, p.knobs).compile()
        state = jax.eval_shape(jax.vmap(p.trainer.init), p.keys, p.knobs)
        epoch = jax.jit(p.trainer.batched_epoch, donate_argnums=0).lower(state).compile()
        p.init, p.epoch = init, epoch
        if p.trainer.config.eval_episodes:
            p.evaluate = jax.jit(jax.vmap(p.trainer.evaluate)).lower(state, p.eval_keys(0)).compile()
        return time.perf_counter() - t0

    with ThreadPoolExecutor(threads or len(programs)) as pool:
        return dict(zip((p.name for p in programs), pool.map(one, programs)))
