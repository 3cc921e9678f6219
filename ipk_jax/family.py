"""One compiled program for many runs (variants x task modes x seeds): every simulator algorithm
is a variant of one learner (`ipk_jax.agents.ipk.agent.IPKAlgo`, docs/method.md §6.10), and what
differs between the runs is held as state (`ipk_jax.agents.base.Knobs`), vmapped.

What may differ inside one program, as traced data:
- the algorithm: IPK-MBPO, MBPO (ζ_bas held at 0, no KL, uniform exploration), SAC (MBPO with no
  model rows) and the basic controller (the prior acting alone, G = 0) (`VariantKnobs`);
- MBPO's rollout length k (rollouts run the program's largest k and keep each run's first k
  steps) and real ratio (each batch's rows picked by a mask), and the model buffer's size (a ring
  of each run's own size inside the largest);
- the seed (each member's key is `jax.random.key(seed)`, as `train sim --run.seed` draws it);
- the task mode: the reward's distance weight (`EnvState.distance_weight`);
- SAC's target entropy; critic LayerNorm (the program's critics have LayerNorm layers if any
  member's has, switched off by `jnp.where` for the others, whose unused LayerNorm parameters get
  zero gradients); G (the program runs the largest G and masks the updates past each member's own;
  update i draws from `fold_in(key, i)`, so the first g updates are a G = g run's);
- IPK-MBPO's kl_mode, the fixed ζ rule beside the family's other rule, ζ_fixed, D0, ζ's step size
  and start (`ZetaParams`).

Everything else stays static and splits the runs into programs (`group`), because it sets shapes or
the structure of the computation: network widths and batch size, the replay buffer's capacity, the
model's training schedule and rollout batch, the dual and tanh ζ rules against each other, the
epoch's and the evaluation's lengths, the env's physics. The paper's comparison differs in none of
these: it is one program.

A program holds a part (SAC updates, the model, the prior's evaluations; `Parts`) where any member
uses it, and a member that does not use a part is unaffected by it. So a member's results equal
its own run's (`Trainer` of `make_algo(member.cmd)`, what `python -m ipk_jax.train sim` with the
same flags trains) up to float reassociation in batched kernels: tests/test_family.py checks it
variant by variant.
"""

from __future__ import annotations

import dataclasses
import pathlib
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
    "algo",
    "mbpo.rollout_length",
    "mbpo.real_ratio",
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
    blank = {field: None for field in TRACED if field.startswith(("sac", "ipk", "mbpo"))}
    blank["algo"] = "ipk"
    blank["ipk.kl_mode"] = "update"
    for field in ("ipk.zeta.d0", "ipk.zeta.zeta_lr", "ipk.zeta.zeta_init", "ipk.zeta.zeta_fixed"):
        blank[field] = getattr(SimCommand().ipk.zeta, field.rsplit(".", 1)[1])
    blank.update(
        {"ipk.zeta.zeta_rule": "dual", "env.mode": "tracking", "env.reward.distance_weight": None, "run": RunConfig()}
    )
    return with_overrides(cmd, blank)


def zeta_rule(member: Member) -> str:
    """The ζ rule a member's program must compile: IPK-MBPO's own; the others hold ζ_bas fixed."""
    return member.cmd.ipk.zeta.zeta_rule if member.cmd.algo == "ipk" else "fixed"


def group(members: list[Member]) -> list[list[Member]]:
    """The members split into programs: equal static parts and one ζ rule besides fixed (a fixed-ζ
    member joins the first program of its static part). Order of first appearance is kept."""
    groups: dict[tuple, list[Member]] = {}
    rules: dict[SimCommand, str] = {}
    for m in members:
        if zeta_rule(m) != "fixed":
            rules.setdefault(static_part(m.cmd), zeta_rule(m))
    for m in members:
        base = static_part(m.cmd)
        rule = zeta_rule(m) if zeta_rule(m) != "fixed" else rules.get(base, "fixed")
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
    for m in members[1:]:
        if static_part(m.cmd) != static_part(first):
            raise ValueError(
                f"{m.variant} ({m.mode}) and {members[0].variant} differ in a static setting; "
                f"group the members with ipk_jax.family.group first"
            )
    owns = [make_algo(m.cmd, env.obs_size, env.action_size, table) for m in members]
    knobs = [
        own.knobs().replace(distance_weight=jnp.float32(m.cmd.env.distance_weight)) for own, m in zip(owns, members)
    ]
    # the largest G and k, LayerNorm layers if any member has them, every part any member uses
    gs = [int(k.sac.updates_per_step) for k in knobs]
    model_ks = [own.mbpo.rollout_length for own in owns if own.parts.model] or [owns[0].mbpo.rollout_length]
    rules = {m.cmd.ipk.zeta.zeta_rule for m in members if m.cmd.algo == "ipk"} - {"fixed"}
    parts = owns[0].parts
    for own in owns[1:]:
        parts = parts.union(own.parts)
    base = owns[0]
    template = dataclasses.replace(
        base,
        sac_config=dataclasses.replace(
            base.sac_config, critic_layer_norm=any(own.sac_config.critic_layer_norm for own in owns)
        ),
        sac_algo=dataclasses.replace(base.sac_algo, updates_per_step=max(1, *gs)),
        mbpo=dataclasses.replace(base.mbpo, rollout_length=max(model_ks)),
        config=dataclasses.replace(
            base.config,
            zeta=dataclasses.replace(base.config.zeta, zeta_rule=rules.pop() if rules else "fixed"),
        ),
        masked_updates=len(set(gs)) > 1,
        parts=parts,
    )
    trainer = Trainer(env, template, first.train)
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *knobs)
    keys = jnp.stack([jax.random.key(m.seed) for m in members])
    return Program(name, members, trainer, keys, stacked, template.masked_updates)


def setup_of(program: Program) -> str:
    """What fixes a program's computation besides its arguments' shapes: its learner (every config
    and the prior's table), its env's and its run's configs."""
    return repr((program.trainer.algo, getattr(program.trainer.env, "config", None), program.trainer.config))


def compile_all(programs: list[Program], exported: pathlib.Path | None = None) -> dict[str, dict[str, float]]:
    """Lower every program's init, epoch and evaluate (Python tracing, under the GIL: one after
    another), then compile them side by side in threads (XLA compiles outside the GIL, and loads
    from the persistent cache); returns per program its `lower_s` and `compile_s` (summed over its
    functions), each function's, and whether its modules were read back. `exported`: a folder of
    exported modules (`ipk_jax.exported`): a program traced before with the same setup and code
    is read from there instead of traced."""
    import time

    from ipk_jax import exported as exporting

    lowered, timing = [], {}
    for p in programs:
        print(f"lowering {p.name} ({len(p.members)} runs)...", flush=True)
        t0 = time.perf_counter()
        state = jax.eval_shape(jax.vmap(p.trainer.init), p.keys, p.knobs)
        funcs = {
            "init": (jax.vmap(p.trainer.init), (p.keys, p.knobs), False),
            "epoch": (p.trainer.batched_epoch, (state,), True),
        }
        if p.trainer.config.eval_episodes:
            funcs["evaluate"] = (jax.vmap(p.trainer.evaluate), (state, p.eval_keys(0)), False)
        read = []
        for name, (fn, args, donate) in funcs.items():
            if exported is None:
                low = jax.jit(fn, donate_argnums=(0,) if donate else ()).lower(*args)
                lowered.append((p, name, low, None))
            else:
                low, out_tree, found = exporting.lowered(name, fn, args, setup_of(p), exported, donate)
                lowered.append((p, name, low, out_tree))
                read.append(found)
        timing[p.name] = {"lower_s": time.perf_counter() - t0, "modules_read": bool(read) and all(read)}

    def compile_one(item):
        p, name, low, out_tree = item
        t0 = time.perf_counter()
        compiled = low.compile()
        return (
            p,
            name,
            compiled if out_tree is None else exporting.Compiled(compiled, out_tree),
            time.perf_counter() - t0,
        )

    print(f"compiling {len(lowered)} functions (loaded from the persistent cache where it has them)...", flush=True)
    with ThreadPoolExecutor(len(lowered)) as pool:
        for p, name, compiled, seconds in pool.map(compile_one, lowered):
            setattr(p, name, compiled)
            timing[p.name][f"{name}_compile_s"] = seconds
            timing[p.name]["compile_s"] = timing[p.name].get("compile_s", 0.0) + seconds
    return timing
