"""One compiled program for many runs (variants x task modes x seeds): every simulator algorithm
is a variant of one learner (`ipk_jax.agents.ipk.agent.IPKAlgo`, docs/method.md §6.10), and what
differs between the runs is held as state (`ipk_jax.agents.base.Knobs`), vmapped.

What may differ inside one program, as traced data:
- the algorithm: IPK-MBPO, MBPO (ζ_bas held at 0, no KL, uniform exploration), SAC (MBPO with no
  model rows) and the basic controller (the prior acting alone, G = 0) (`VariantKnobs`);
- MBPO's rollout length k (each range of the members' order rolls out its largest k, and each run
  keeps its first k steps) and real ratio (each batch's rows picked by a mask), and the model buffer's size (a ring
  of each run's own size inside the largest);
- the seed (each member's key is `jax.random.key(seed)`, as `train sim --run.seed` draws it);
- the task mode: the reward's distance weight (`EnvState.distance_weight`);
- SAC's target entropy; critic LayerNorm (the program's critics have LayerNorm layers if any
  member's has, switched off by `jnp.where` for the others, whose unused LayerNorm parameters get
  zero gradients); G (update i draws from `fold_in(key, i)`, so the first g updates are a G = g
  run's: round g runs the members with G > g);
- IPK-MBPO's kl_mode, the fixed ζ rule beside the family's other rule, ζ_fixed, D0, ζ's step size
  and start (`ZetaParams`).

Everything else stays static and splits the runs into programs (`group`), because it sets shapes or
the structure of the computation: network widths and batch size, the replay buffer's capacity, the
model's training schedule and rollout batch, the dual and tanh ζ rules against each other, the
epoch's and the evaluation's lengths, the env's physics. The paper's comparison differs in none of
these: it is one program.

A program holds a part (SAC updates, the model, the prior's evaluations; `Parts`) where any member
uses it, and computes it only for the members that use it: which members use what (`Use`: the prior's
evaluations, the model and its rollout length, G) is known when the program is built, so the
members are ordered by it (`ordered_layout`) and each part runs on its static range of the
members' vmap (`ipk_jax.agents.slices`, gathered and scattered inside the one jit): the model's
training on the members that use a model, its rollouts on each range of one rollout length, round g
of a step's SAC updates on the members with G > g, the evaluation of the actor alone and the prior
on IPK-MBPO's members. A member inside a range that does not use its part (where the uses cannot all
be ranges at once) is unaffected by it. So a member's results equal its own run's (`Trainer` of
`make_algo(member.cmd)`, what `python -m ipk_jax.train sim` with the same flags trains) up to float
reassociation in batched kernels of other widths: tests/test_family.py checks it variant by variant.

This is the one engine for many runs: the sweep (`ipk_jax.sweep`), the comparison
(`experiments/paper.py`) and `experiments/compare.py` build member lists, `programs` groups and
builds them, `compile_all` lowers and compiles them once, and `runner` is the `EpochRunner` over
them whose metrics come back per member (padding dropped). A program's members are one vmap,
sharded over the local devices, each device's share (block) holding the same uses in the same
order (`Layout` with its `index`). On the CPU the training step runs over the members in equal
chunks (`ChunkedSteps`, a `lax.map` inside the step) that keep the MJX batch on the inline path of
jaxlib 0.10's batched Cholesky, which every MJX step calls: past it the Cholesky splits the batch
over XLA:CPU's thread pool and waits on it, which deadlocks where two run at once, as a step and a
reset do (benchmarks/xla_cpu_hang_repro.py); everything else runs over every member at once.
`Layout.of` and `laid_out` keep the former layout, whole epochs as a `lax.map` over vmapped chunks
(benchmarks/train_sps.py --layouts chunks). With `jax.distributed` each process builds the members
of its share (`process_share`) on its local devices (`local_env`).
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
from ipk_jax.agents.slices import AXIS, Slices
from ipk_jax.commands import RunConfig, SimCommand
from ipk_jax.loops.epochs import EpochRunner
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
    "ipk.rollout_policy",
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
    blank["ipk.rollout_policy"] = "fused"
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


class LayoutError(ValueError):
    """Members that cannot be laid out (the message names the field and the bound)."""


# jaxlib 0.10's batched CPU LAPACK kernels split a batch over the intra-op pool, and wait on it,
# from this cost (batch x floor(n^3 / 3)) on; see benchmarks/xla_cpu_hang_repro.py.
LAPACK_SPLIT_COST = 200_000


def lapack_inline_batch(n: int) -> int:
    """The most n x n matrices one batched CPU Cholesky runs inline: its chunks are
    max(ceil(batch / threads), ceil(LAPACK_SPLIT_COST / floor(n^3 / 3))), never fewer than the batch."""
    return max(1, -(-LAPACK_SPLIT_COST // max(1, n**3 // 3)))


def chunk_size(chunk: int, platform: str, nv: int, num_envs: int, per_device: int) -> int:
    """Members per vmapped chunk. `chunk` 0: all of them on a GPU/TPU, and on the CPU the most
    whose MJX batch (chunk x num_envs) stays on the Cholesky's inline path; a CPU batch past that
    path (which deadlocks) is refused."""
    if platform != "cpu":
        return chunk or per_device
    limit = lapack_inline_batch(nv)
    runs = min(chunk, per_device) if chunk else 1  # members in the largest chunk
    if runs * num_envs > limit:
        field = f"chunk={chunk}" if chunk else f"sim.train.num_envs={num_envs}"
        raise LayoutError(
            f"{field}: on the CPU a chunk's MJX batch of {runs} x {num_envs} {nv}x{nv} Cholesky "
            f"factorisations would leave jaxlib's inline path (at most {limit} matrices), which deadlocks "
            f"(benchmarks/xla_cpu_hang_repro.py); chunk x sim.train.num_envs must be <= {limit}"
        )
    return chunk or min(per_device, limit // num_envs)


@dataclasses.dataclass(frozen=True)
class Layout:
    """Runs as a (chunks, width) grid: `lax.map` over the chunks, each a vmap of `width` runs
    sharded over the local devices. `index` (None: the runs in order, the last repeated past them)
    is the run at each row, chunk by chunk; rows past the real runs repeat one and are dropped."""

    chunks: int
    width: int
    index: tuple[int, ...] | None = None

    @classmethod
    def of(cls, runs: int, devices: int, chunk: int) -> "Layout":
        per_device = -(-runs // devices)
        chunks = -(-per_device // max(1, min(chunk, per_device)))
        return cls(chunks, devices * -(-per_device // chunks))  # equal chunks: the least padding

    @property
    def rows(self) -> int:
        return self.chunks * self.width

    def pad(self, runs: list) -> list:
        if self.index is not None:
            return [runs[i] for i in self.index]
        return runs + runs[-1:] * (self.rows - len(runs))

    def grid(self, tree):
        """Leading axis of `rows` -> (chunks, width)."""
        return jax.tree.map(lambda x: x.reshape((self.chunks, self.width) + x.shape[1:]), tree)

    @staticmethod
    def flat(tree):
        return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), tree)

    def place(self, tree, runs: int):
        """(runs, ...) -> padded (chunks, width, ...)."""
        index = jnp.asarray(self.pad(list(range(runs))))
        return self.grid(jax.tree.map(lambda x: x[index], tree))

    def runs(self, tree, runs: int):
        """(chunks, width, ...) -> (runs, ...): the padding dropped."""
        if self.index is None:
            return jax.tree.map(lambda x: x[:runs], self.flat(tree))
        rows = jnp.asarray([self.index.index(i) for i in range(runs)])
        return jax.tree.map(lambda x: x[rows], self.flat(tree))


@dataclasses.dataclass(frozen=True)
class Use:
    """What a member computes (static): a family program orders its members by it so that the members
    of each part sit together (`ipk_jax.agents.slices`)."""

    prior: bool  # evaluates the actor alone and the prior
    model: bool  # trains a model and rolls it out
    updates: int  # G (0: learns nothing)
    rollout: int  # k of its model rollouts (0 without a model)

    @property
    def order(self) -> tuple:
        return (not self.prior, not self.model, -self.updates, -self.rollout)


def use_of(algo) -> Use:
    """A member's `Use`, read from its own algorithm (`make_algo` of its command)."""
    parts = algo.parts
    return Use(
        prior=parts.prior,
        model=parts.model,
        updates=algo.sac_algo.updates_per_step if parts.learner else 0,
        rollout=algo.mbpo.rollout_length if parts.model else 0,
    )


def span(block: list[Use], used) -> tuple[int, int]:
    """[lo, hi) of the rows of `block` (a chunk's members in order) that `used` selects, as one range
    (the members between that do not use it run it too, and are unaffected by it)."""
    rows = [r for r, u in enumerate(block) if used(u)]
    return (rows[0], rows[-1] + 1) if rows else (0, 0)


def slices_of(block: list[Use], platform: str) -> Slices:
    """The static ranges of every part over a block's members (in the program's order). The model's
    epochs run batched until one member trains on where width is cheap (a GPU's), on the CPU one
    member after another from the start (`Slices.together`)."""
    model = span(block, lambda u: u.model)
    rollouts: list[list[int]] = []  # runs of one k inside the model's range
    for r in range(*model):
        k = block[r].rollout
        if rollouts and (k == 0 or k == rollouts[-1][2]):
            rollouts[-1][1] = r + 1
        else:
            rollouts.append([r, r + 1, k])
    for run in rollouts:  # a range's steps cover its longest k
        run[2] = max(block[r].rollout for r in range(run[0], run[1]))
    g_max = max(u.updates for u in block)
    return Slices(
        width=len(block),
        model=model,
        rollouts=tuple(tuple(run) for run in rollouts),
        rounds=tuple(span(block, lambda u, g=g: u.updates > g) for g in range(g_max)),
        prior=span(block, lambda u: u.prior),
        together=0 if platform == "cpu" else 1,
    )


def ordered_layout(uses: list[Use], devices: int) -> tuple[Layout, list[Use]]:
    """Members laid out in one chunk of `devices` blocks (a device's share each), ordered by `Use`
    so that every block holds the same uses in the same order: each use gets ceil(its members /
    devices) rows of every block (the last of its members repeated where they run out). Returns
    the layout and a block's uses."""
    kinds: dict[Use, list[int]] = {}
    for i in sorted(range(len(uses)), key=lambda i: uses[i].order):
        kinds.setdefault(uses[i], []).append(i)
    rows = {u: -(-len(ms) // devices) for u, ms in kinds.items()}
    index = []
    for b in range(devices):
        for u, ms in kinds.items():
            part = ms[b * rows[u] : (b + 1) * rows[u]]
            index += part + [part[-1] if part else ms[-1]] * (rows[u] - len(part))
    block = [u for u in kinds for _ in range(rows[u])]
    return Layout(1, devices * len(block), tuple(index)), block


class ChunkedSteps:
    """A family program's simulator where its members' MJX batch would leave the inline path of
    jaxlib's batched CPU Cholesky (`chunk_size`): its training step (`step_autoreset`, whose step and
    reset factor two batches at once, the case that deadlocks) runs over the program's members in
    equal chunks of at most `chunk` (a `lax.map` inside the step), while the rest of the program runs
    over every member at once; everything else is the simulator's own (the evaluation's `jit_step`
    factors one batch at a time, which finishes at any size)."""

    def __init__(self, env, chunk: int):
        self.env, self.chunk = env, chunk

    def __getattr__(self, name):
        return getattr(self.env, name)

    def step_autoreset(self, state, action):
        full = jax.lax.all_gather((state, action), AXIS)  # every member's, under the runs' vmap
        width = jax.tree.leaves(full)[0].shape[0]
        chunks = -(-width // self.chunk)
        size = -(-width // chunks)  # equal chunks: the least padding
        rows = jnp.minimum(jnp.arange(chunks * size), width - 1)
        grid = jax.tree.map(lambda x: x[rows].reshape((chunks, size) + x.shape[1:]), full)
        out = jax.lax.map(lambda a: jax.vmap(self.env.step_autoreset)(*a), grid)
        i = jax.lax.axis_index(AXIS)
        return jax.tree.map(lambda x: x.reshape((chunks * size,) + x.shape[2:])[i], out)


def layout_for(runs: int, devices, chunk: int, nv: int, num_envs: int) -> Layout:
    """The layout of `runs` members on `devices` (see `chunk_size`; `nv`: the MJX model's)."""
    per_device = -(-runs // len(devices))
    return Layout.of(runs, len(devices), chunk_size(chunk, devices[0].platform, nv, num_envs, per_device))


def block_limit(env, num_envs: int, chunk: int, devices) -> int:
    """The most runs of one device's share of a chunk: `chunk` where given, else on the CPU the most
    whose MJX batch stays on the Cholesky's inline path (`chunk_size`), elsewhere any number."""
    nv = env.mjx_model.nv if hasattr(env, "mjx_model") else 0
    return chunk_size(chunk, devices[0].platform, nv, num_envs, 1 << 30)


def env_layout(runs: int, env, num_envs: int, chunk: int = 0, devices=None) -> Layout:
    """`layout_for` on `env` (an env without an MJX model factors nothing) and the local devices."""
    nv = env.mjx_model.nv if hasattr(env, "mjx_model") else 0
    return layout_for(runs, devices or jax.local_devices(), chunk, nv, num_envs)


def named_epoch(trainer: Trainer):
    """`Trainer.batched_epoch` with the runs' vmap named `slices.AXIS`, for the parts that run on
    their members' range alone (`ipk_jax.agents.slices`)."""

    def one(run, env_steps, epoch):
        return trainer.epoch(run.replace(env_steps=env_steps, epoch=epoch))

    return lambda ts: jax.vmap(one, in_axes=(0, None, None), axis_name=AXIS)(ts, ts.env_steps[0], ts.epoch[0])


def sliced_evaluate(trainer: Trainer):
    """The evaluation of a block of runs ordered by `Use`: the members in `slices.prior` evaluate the
    actor alone and the prior besides the executed policy, the others the executed policy alone (their
    actor_ and prior_ figures NaN: their own runs have none)."""
    algo = trainer.algo
    lo, hi = algo.slices.prior
    plain = Trainer(
        trainer.env, dataclasses.replace(algo, parts=dataclasses.replace(algo.parts, prior=False)), trainer.config
    )

    def evaluate(ts, keys):
        pieces = [(a, b, t) for a, b, t in ((0, lo, plain), (lo, hi, trainer), (hi, algo.slices.width, plain)) if b > a]
        outs = []
        for a, b, t in pieces:
            args = jax.tree.map(lambda x: x[a:b], (ts, keys))
            if outs:  # one piece after the other: the CPU's batched Cholesky must not run two at once
                args, _ = jax.lax.optimization_barrier((args, outs[-1]))
            outs.append(jax.vmap(t.evaluate)(*args))
        names = max(outs, key=len)
        return {
            name: jnp.concatenate(
                [
                    out[name] if name in out else jnp.full((b - a,) + names[name].shape[1:], jnp.nan, names[name].dtype)
                    for out, (a, b, _) in zip(outs, pieces)
                ]
            )
            for name in names
        }

    return evaluate


def grid_functions(trainer: Trainer, chunks: int, devices: int = 1) -> dict:
    """init(keys, knobs), epoch(state) and evaluate(state, keys) over (chunks, width) trees: the
    epoch and the evaluation a `lax.map` over the chunks, or with one chunk (a GPU's) called on it
    directly, so that the state is not copied into a map's stacked output every epoch. A learner
    with `slices` runs each chunk as `devices` blocks, its parts on their ranges of each block."""

    def over_chunks(fn):
        if chunks == 1:
            return lambda *args: jax.tree.map(lambda x: x[None], fn(*jax.tree.map(lambda x: x[0], args)))
        return lambda *args: jax.lax.map(lambda a: fn(*a), args)

    def over_blocks(fn):  # a chunk's width -> (devices, block): the ranges are a block's
        if devices == 1:
            return fn
        split = lambda tree: jax.tree.map(lambda x: x.reshape((devices, -1) + x.shape[1:]), tree)
        return lambda *args: jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), jax.vmap(fn)(*split(args)))

    sliced = getattr(trainer.algo, "slices", None) is not None
    if sliced or isinstance(trainer.env, ChunkedSteps):  # parts that gather their members
        epoch = over_blocks(named_epoch(trainer))
    else:
        epoch = trainer.batched_epoch
    evaluate = over_blocks(sliced_evaluate(trainer)) if sliced else jax.vmap(trainer.evaluate)
    return {"init": jax.vmap(jax.vmap(trainer.init)), "epoch": over_chunks(epoch), "evaluate": over_chunks(evaluate)}


def run_sharding(layout: Layout, devices):
    """The sharding of (chunks, width, ...) trees: the width over `devices`."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    if layout.width % len(devices):
        raise ValueError(f"layout width {layout.width} is not a multiple of the {len(devices)} devices")
    return NamedSharding(Mesh(devices, ("runs",)), PartitionSpec(None, "runs"))


def laid_out(trainer: Trainer, layout: Layout, devices):
    """(init, epoch, evaluate, sharding) of `trainer` laid out as `layout` over `devices`, jitted:
    they take and give (chunks, width, ...) trees sharded along width; epoch donates its state."""
    sharding = run_sharding(layout, devices)
    fns = grid_functions(trainer, layout.chunks, len(devices))
    return (
        jax.jit(fns["init"], out_shardings=sharding),
        jax.jit(fns["epoch"], out_shardings=sharding, donate_argnums=(0,)),
        jax.jit(fns["evaluate"], out_shardings=sharding),
        sharding,
    )


def process_share(items: list, index: int, count: int) -> list:
    """Process `index`'s contiguous share of `items` (sizes differ by at most one)."""
    if len(items) < count:
        raise LayoutError(f"{len(items)} configurations for {count} processes: use at most {len(items)} processes")
    size, extra = divmod(len(items), count)
    start = index * size + min(index, extra)
    return items[start : start + size + (index < extra)]


def local_env(config):
    """The simulator with its MJX model and rest state on this process's first device: mjx.put_model
    and put_data pick jax.devices()[0], which under jax.distributed is process 0's device."""
    import mujoco
    from mujoco import mjx

    from ipk_jax.envs import ContinuumEnv

    env = ContinuumEnv(config)
    if jax.process_count() > 1:
        m, device = env.robot.mj_model, jax.local_devices()[0]
        rest = mujoco.MjData(m)
        mujoco.mj_forward(m, rest)
        env.mjx_model, env._rest_data = mjx.put_model(m, device=device), mjx.put_data(m, rest, device=device)
    return env


@dataclasses.dataclass
class Program:
    """A family program: its members, the trainer they share, their stacked keys and knobs, their
    layout on the local devices, and the jitted (or, after `compile_all`, compiled) init / epoch /
    evaluate over the layout's (chunks, width) grid."""

    name: str
    members: list[Member]
    trainer: Trainer
    keys: jax.Array  # (members,) PRNG keys
    knobs: Knobs  # stacked along (members,)
    masked_updates: bool
    layout: Layout
    devices: list
    uses: list[Use]  # each member's (`use_of` its own algorithm)
    init: Any = None  # (keys, knobs) -> state
    epoch: Any = None  # state -> (state, metrics); donates its argument
    evaluate: Any = None  # (state, keys) -> metrics; None without evaluation episodes

    def __post_init__(self):
        init, epoch, evaluate, self.sharding = laid_out(self.trainer, self.layout, self.devices)
        self.init, self.epoch = self.init or init, self.epoch or epoch
        if self.trainer.config.eval_episodes:
            self.evaluate = self.evaluate or evaluate

    def placed(self, tree):
        """A (members, ...) tree on the layout's grid, padded, sharded."""
        return jax.device_put(self.layout.place(tree, len(self.members)), self.sharding)

    def start(self):
        """The initial state: each member's own key and knobs."""
        return self.init(*self.placed((self.keys, self.knobs)))

    def per_member(self, metrics):
        """Metrics over the grid -> (members, ...), the padding dropped."""
        return self.layout.runs(metrics, len(self.members))

    def reported(self, index: int, metrics: dict) -> dict:
        """Member `index`'s figures among `metrics` (one member's, or per member): those its own run
        reports, without the evaluations of the actor alone and the prior where it has none."""
        if self.uses[index].prior:
            return metrics
        extra = tuple(f"eval_{prefix}" for prefix in getattr(self.trainer.algo, "eval_policies", {}) if prefix)
        return {k: v for k, v in metrics.items() if not (extra and k.startswith(extra))}

    def eval_keys(self, epoch_index: int) -> jax.Array:
        """Each member's evaluation key after epoch `epoch_index` (0-based), as `train sim` draws
        it: the same routes for every variant of a seed."""
        from ipk_jax.experiment import eval_key

        return jnp.stack([eval_key(m.seed, epoch_index) for m in self.members])


def own_trainer(member: Member, env, table) -> Trainer:
    """The trainer of the member's own run (what `train sim` builds from its command)."""
    return Trainer(env, make_algo(member.cmd, env.obs_size, env.action_size, table), member.cmd.train)


def build(members: list[Member], table, env, name: str, chunk: int = 0) -> Program:
    """One program for `members` (one group of `group`) on `env` (whose reward's distance weight
    the members' knobs replace), laid out on the local devices ordered by their `Use`
    (`ordered_layout`; `chunk`: the most members of one chunk of the training step, 0 automatic:
    `block_limit`)."""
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
    devices = jax.local_devices()
    uses = [use_of(own) for own in owns]
    layout, block = ordered_layout(uses, len(devices))
    if len(block) > block_limit(env, first.train.num_envs, chunk, devices):  # the CPU's MJX batch
        env = ChunkedSteps(env, block_limit(env, first.train.num_envs, chunk, devices))
    if len(set(uses)) > 1:  # each part on the members that use it
        template = dataclasses.replace(template, slices=slices_of(block, devices[0].platform))
    trainer = Trainer(env, template, first.train)
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *knobs)
    keys = jnp.stack([jax.random.key(m.seed) for m in members])
    return Program(name, members, trainer, keys, stacked, template.masked_updates, layout, devices, uses)


def programs(members: list[Member], table, env, stem: str, chunk: int = 0) -> list[Program]:
    """The members' programs (`group`, then `build`): one is named `stem`, several stem0, stem1, ..."""
    groups = group(members)
    names = [stem] if len(groups) == 1 else [f"{stem}{i}" for i in range(len(groups))]
    return [build(g, table, env, name, chunk) for g, name in zip(groups, names)]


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
        fns = grid_functions(p.trainer, p.layout.chunks, len(p.devices))
        start = p.placed((p.keys, p.knobs))
        state = jax.tree.map(
            lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=p.sharding), jax.eval_shape(fns["init"], *start)
        )
        funcs = {"init": (start, False), "epoch": ((state,), True)}
        if p.evaluate is not None:
            funcs["evaluate"] = ((state, p.placed(p.eval_keys(0))), False)
        read = []
        for name, (args, donate) in funcs.items():
            # exported modules hold one device's program; a sharded one is traced
            if exported is None or len(p.devices) > 1:
                lowered.append((p, name, getattr(p, name).lower(*args), None))
            else:
                low, out_tree, found = exporting.lowered(name, fns[name], args, setup_of(p), exported, donate)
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


def _counter(states, field: str) -> int:
    """A step counter of the programs' states (they move together)."""
    import numpy as np

    return int(np.asarray(getattr(next(iter(states.values())), field)).ravel()[0])


def epoch_of(states) -> int:
    """Epochs done in the programs' states."""
    return _counter(states, "epoch")


def runner(programs: list[Program]) -> EpochRunner:
    """Every program as one `EpochRunner` over the dict of their states (program name -> state); an
    epoch's metrics are program name -> (members, ...) arrays. An epoch runs each program's epoch
    and then its evaluation, dispatched one after another so the device runs them back to back.
    The evaluation routes of epoch e are each member's `eval_key(seed, e)`, as `train sim` draws
    them."""

    def epoch(states):
        e = epoch_of(states)
        new, metrics = {}, {}
        for p in programs:
            new[p.name], out = p.epoch(states[p.name])
            if p.evaluate is not None:
                out = {**out, **p.evaluate(new[p.name], p.placed(p.eval_keys(e)))}
            metrics[p.name] = p.per_member(out)
        return new, metrics

    return EpochRunner(
        init=lambda key: {p.name: p.start() for p in programs},  # each member's own key
        epoch=epoch,
        evaluate=None,  # in `epoch`, with each member's keys
        epoch_of=epoch_of,
        steps_per_epoch=programs[0].trainer.config.steps_per_epoch,
        loss_names=(),  # one member's NaN does not stop the others
        params_of=lambda states: None,
        env_steps_of=lambda states: _counter(states, "env_steps"),
        commit=False,  # the states are laid out on the local devices
    )
