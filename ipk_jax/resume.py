"""`--resume`: a run's saved command, with what the new command line may change there (each
command's `resume_safe` settings), checked before anything is written."""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Any, Mapping

from ipk_jax import checkpoint
from ipk_jax.records import DamagedRecord, from_jsonable, missing_only_a_line_end, read_history
from ipk_jax.rundir import CHECKPOINTS, NO_CHECKPOINT, PRIOR, read_prior


def leaf_settings(config, prefix: str = "") -> dict[str, Any]:
    """Dotted names (as in the flags, with '_') and values of a config's settings, nested ones included."""
    out = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            out.update(leaf_settings(value, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = value
    return out


def with_settings(config, values: dict[str, Any]):
    """`config` with the dotted settings in `values` replaced."""
    top, nested = {}, {}
    for name, value in values.items():
        head, _, rest = name.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            top[head] = value
    for head, sub in nested.items():
        top[head] = with_settings(getattr(config, head), sub)
    return dataclasses.replace(config, **top)


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def given_settings(cmd, argv: list[str] | None) -> set[str]:
    """Settings of `cmd` that were asked for: those named by a flag in `argv`, and those that
    differ from the command's defaults (all a command built in code can show)."""
    values = leaf_settings(cmd)
    given = {name for name, default in leaf_settings(type(cmd)()).items() if values[name] != default}
    for token in argv or ():
        if not token.startswith("--"):
            continue
        name = token[2:].split("=", 1)[0].replace("-", "_")
        head, dot, last = name.rpartition(".")
        if name in values:
            given.add(name)
        elif last.startswith("no_") and head + dot + last[3:] in values:  # --run.no-progress
            given.add(head + dot + last[3:])
    given.discard("resume")
    return given


def saved_command(path: pathlib.Path, commands: Mapping[str, type]) -> tuple[str, Any]:
    """(name, command) of the run in `path`, read from its config.json as the first of `commands`
    (name -> command class) that takes it; ValueError when there is none or it is none of theirs."""
    config = path / "config.json"
    if not config.is_file():
        raise ValueError(f"--resume {path}: not a run directory (no config.json)")
    try:
        saved = json.loads(config.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"--resume {path}: config.json is unreadable ({err})") from None
    if isinstance(saved, dict):
        saved.pop("resume", None)
        saved.pop("init_from", None)  # where a real run's state first came from; a resume takes its own
        from ipk_jax import validate

        for name, cls in commands.items():
            try:
                validate.check_data(cls, saved)
                return name, from_jsonable(cls, saved)
            except validate.UnknownSetting:  # another command's fields
                continue
            except (ValueError, TypeError) as err:  # its fields, with a value they refuse: name it
                raise ValueError(f"--resume {path}: config.json of a `{name}` run: {err}") from None
    raise ValueError(f"--resume {path}: config.json is not the config of a {' / '.join(commands)} run")


def resumed_command(cmd, argv: list[str] | None, commands: Mapping[str, type], stated: tuple[str, ...] = ()):
    """The command `--resume` runs: the run's saved one, with those of the command's `resume_safe`
    settings that were given (`argv`: the command line, see `given_settings`; `stated`: settings a
    caller states, taken from `cmd` whatever their value); `commands` (name -> class) are the
    commands a run may have been made by, `cmd`'s among them. Without `cmd.resume`,
    `cmd`. Raises ValueError, before anything is written, for a run of another command, a flag that
    would change another saved setting, a run with no checkpoint, a prior.json missing (where the
    command's `prior_algos` act on one) or damaged, nothing left to run, or a missing history. Applied to its own result it returns the same command."""
    if cmd.resume is None:
        return cmd
    path = pathlib.Path(cmd.resume)
    name = next(n for n, cls in commands.items() if cls is type(cmd))
    saved_name, old = saved_command(path, commands)
    if saved_name != name:
        raise ValueError(
            f"--resume {path}: that is a `{saved_name}` run, not a `{name}` one; continue it with "
            f"`python -m ipk_jax.train {saved_name} --resume {path}`"
        )
    safe = type(cmd).resume_safe
    new, was = leaf_settings(cmd), leaf_settings(old)
    changed = sorted(s for s in given_settings(cmd, argv) | set(stated) if new[s] != was[s])
    refused = [s for s in changed if s not in safe]
    if refused:
        shown = ", ".join(f"{flag(s)} {new[s]!r} (the run has {was[s]!r})" for s in refused)
        raise ValueError(
            f"--resume {path}: {shown}: a resumed run keeps its saved settings, only "
            f"{', '.join(flag(s) for s in safe)} may be given; start a new run to change others"
        )
    merged = dataclasses.replace(with_settings(old, {s: new[s] for s in changed}), resume=path)

    ckpt_dir = path / CHECKPOINTS
    if not checkpoint.all_steps(ckpt_dir):
        raise ValueError(f"--resume {path}: {NO_CHECKPOINT}")
    if merged.algo in type(merged).prior_algos or (path / PRIOR).exists():  # read here, before anything compiles
        try:
            read_prior(path / PRIOR)
        except DamagedRecord as err:
            raise ValueError(
                f"--resume {path}: {err}; a resumed run acts on the prior it learned with, so it is "
                f"not calibrated again: put the file back, or start a new run"
            ) from None
    try:
        meta = checkpoint.read_metadata(ckpt_dir, warn=False)  # the run's restore names what it skips
    except checkpoint.CheckpointCorruptError as err:
        raise ValueError(f"--resume {path}: {err}") from None
    length, counter, history = type(cmd).run_length
    done, total, unit = int(meta.get(counter, 0)), leaf_settings(merged)[length], length.rpartition(".")[2]
    if done >= total:
        raise ValueError(
            f"--resume {path}: the run has done {done} of its {total} {unit}; pass "
            f"{flag(length)} N with N > {done} to go on"
        )
    # Every finished epoch (episode) is logged before it is saved, so the history reaches the checkpoint.
    env_steps = int(meta.get("env_steps", 0))
    csv_path = path / history
    try:
        rows, cut = read_history(csv_path) if csv_path.is_file() else ([], None)
    except DamagedRecord as err:
        raise ValueError(f"--resume {path}: {err}; put the file back, or start a new run") from None
    logged = [r.get("env_steps", 0) for r in rows]
    if env_steps > 0 and max(logged, default=0) < env_steps:
        what = (
            f"ends at env step {int(max(logged))}" if logged else ("is empty" if csv_path.is_file() else "is missing")
        )
        advice = "Put the file back, or start a new run"
        if cut is not None and missing_only_a_line_end(csv_path):  # whole, or cut inside its last cell
            what += f" (row {cut}, after it, has no line end: it may be cut off)"
            advice = f"If row {cut} is whole, end the file with a line end (echo >> {csv_path}) and resume; else start a new run"
        elif cut is not None:  # a cut-off row counts for nothing: its values are not all there
            what += f" (row {cut}, after it, is cut off: the file ends inside it)"
        raise ValueError(
            f"--resume {path}: {history} {what}, but the checkpoint is at env step {env_steps} "
            f"(after {done} {unit}); resuming would lose that history. {advice}"
        )
    return merged
