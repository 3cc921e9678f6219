"""Settings checked before a run directory is made, the same for the command line, config files
(YAML, JSON) and the Python API: every value has its field's type (an integer where the field
holds one, a finite real number where it holds a float, one of the allowed names), and the
bounds that follow from dtypes and memory hold (the seed, the run's env-step count, the replay
buffer against the memory it would take). Each ValueError names the field and what is allowed.

The configs' own `__post_init__` checks (and `ipk_jax.agents.registry.check`) say what a value
means; this module says whether it can be one at all, so that they never meet a string where a
number belongs, and a run never fails on a value after its directory is made."""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
import pathlib
import types
import typing
from typing import Any, Literal, Mapping

SEED_BOUND = 2**32  # numpy's and gymnasium's seeds (and JAX's key) take 32-bit unsigned seeds
INT32_MAX = 2**31 - 1  # counts, sizes and step numbers live in int32 arrays (JAX's default integer)
# Fields whose range is not int32's: (low, high, why).
INT_RANGES = {"run.seed": (0, SEED_BOUND - 1, "numpy's and gymnasium's seeds are 32-bit unsigned")}


class UnknownSetting(ValueError):
    """Data that is not this command's config: a name it has no field for, or a group of
    settings where a single value belongs (or the other way round)."""


def _is_group(hint: Any) -> bool:
    return isinstance(hint, type) and dataclasses.is_dataclass(hint)


def _int_problem(name: str, value: Any) -> str | None:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        return "must be an integer"
    low, high, why = INT_RANGES.get(name, (-INT32_MAX - 1, INT32_MAX, "the trainers count in int32"))
    if not low <= value <= high:
        return f"must be in [{low}, {high}] ({why})"
    return None


def _problem(name: str, value: Any, hint: Any) -> str | None:
    """What `value` would have to be to fit the annotation `hint`, or None where it fits."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        return None if any(value == a and type(value) is type(a) for a in args) else f"must be one of {list(args)}"
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        problems = [_problem(name, value, a) for a in args if a is not type(None)]
        if any(p is None for p in problems):
            return None
        return " or ".join(problems) + (" or unset (null)" if type(None) in args else "")
    if origin is tuple:
        if not isinstance(value, (tuple, list)):
            return "must be a list"
        items = args[:1] * len(value) if len(args) == 2 and args[1] is Ellipsis else args
        if len(items) != len(value):
            return f"must be a list of {len(items)}"
        for i, (item, item_hint) in enumerate(zip(value, items)):
            problem = _problem(name, item, item_hint)
            if problem:
                return f"item {i} ({item!r}) {problem}"
        return None
    if hint is bool:
        return None if isinstance(value, bool) else "must be true or false"
    if hint is int:
        return _int_problem(name, value)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            return "must be a number"
        return None if math.isfinite(value) else "must be a finite number (not NaN or infinite)"
    if hint is str:
        return None if isinstance(value, str) else "must be a string"
    if hint is pathlib.Path:
        return None if isinstance(value, (str, os.PathLike)) else "must be a path"
    if _is_group(hint):
        return None if isinstance(value, hint) else f"must be a {hint.__name__}"
    return None


def check_value(name: str, value: Any, hint: Any) -> None:
    """ValueError naming the setting `name` unless `value` fits its annotation `hint`."""
    problem = _problem(name, value, hint)
    if problem:
        raise ValueError(f"{name}={value!r}: {problem}")


def _fields(cls) -> dict[str, Any]:
    """Field name -> resolved annotation of a config dataclass."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _check_structure(cls, data: Mapping, prefix: str) -> None:
    fields = _fields(cls)
    for key, value in data.items():
        name = prefix + str(key)
        if key not in fields:
            raise UnknownSetting(
                f"{name}: no such setting (the settings of {prefix or 'the command'} are {sorted(fields)})"
            )
        if _is_group(fields[key]) != isinstance(value, Mapping):
            what = "a group of settings" if _is_group(fields[key]) else "a single value"
            raise UnknownSetting(f"{name}: expected {what}, got {value!r}")
        if isinstance(value, Mapping):
            _check_structure(fields[key], value, name + ".")


def _check_values(cls, data: Mapping, prefix: str) -> None:
    for key, hint in _fields(cls).items():
        if key in data:
            if _is_group(hint):
                _check_values(hint, data[key], f"{prefix}{key}.")
            else:
                check_value(prefix + key, data[key], hint)


def check_data(cls, data: Mapping) -> None:
    """Check the nested settings of a config file (as `ipk_jax.records.to_jsonable` writes a command)
    against the command class `cls`, before anything is built from them. UnknownSetting where the
    data is not `cls`'s config at all; ValueError naming the first field with a bad value."""
    if not isinstance(data, Mapping):
        raise UnknownSetting(f"expected a mapping of settings, got {type(data).__name__}")
    _check_structure(cls, data, "")
    _check_values(cls, data, "")


def check_settings(cls, settings: Mapping[str, Any]) -> None:
    """Check dotted settings ("train.epochs": 3, as the Python API takes them) against the command
    class `cls`; ValueError naming the first bad one."""
    for name, value in settings.items():
        hint: Any = cls
        for part in name.split("."):
            hint = _fields(hint)[part]
        if _is_group(hint) and isinstance(value, Mapping):
            check_data(hint, value)
        else:
            check_value(name, value, hint)


def config_file(path: str | os.PathLike) -> dict:
    """The settings a config file holds: JSON as `config.json` saves it, or the same as YAML
    (.yaml/.yml). ValueError naming the file (and, for a syntax error, the line)."""
    file = pathlib.Path(path)
    try:
        text = file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"--config {path}: unreadable ({err})") from None
    if file.suffix in (".yaml", ".yml"):
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
            problem = getattr(err, "problem", None) or str(err).splitlines()[0]
            raise ValueError(f"--config {path}: YAML syntax error{where}: {problem}") from None
    else:
        import json

        try:
            data = json.loads(text)
        except ValueError as err:  # the message holds the line and column
            raise ValueError(f"--config {path}: unreadable, not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"--config {path}: expected a mapping of settings, got {type(data).__name__}")
    return data


# ---------------------------------------------------------------------------- bounds of a run


def leaves(config, prefix: str = ""):
    """(dotted name, value, annotation) of every setting of a built config, nested ones included."""
    for key, hint in _fields(type(config)).items():
        value = getattr(config, key)
        if _is_group(hint) and dataclasses.is_dataclass(value):
            yield from leaves(value, f"{prefix}{key}.")
        else:
            yield prefix + key, value, hint


def memory_limit() -> tuple[int, str]:
    """(bytes, what) of the memory one buffer may take at most: the host's physical memory, or
    the accelerator's where that is smaller (a trainer's state lives on the device)."""
    limit, where = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "the host's memory"
    import jax

    device = jax.devices()[0]
    stats = device.memory_stats() or {}  # None on the CPU backend
    if stats.get("bytes_limit") and stats["bytes_limit"] < limit:
        limit, where = int(stats["bytes_limit"]), f"{device.device_kind}'s memory"
    return limit, where


def replay_bytes(capacity: int, obs_size: int, action_size: int) -> int:
    """Bytes a replay buffer of `capacity` rows takes (its row: `ipk_jax.agents.base.Transition.example`)."""
    import jax

    from ipk_jax.agents.base import Transition

    row = Transition.example(obs_size, action_size).row()
    return capacity * sum(leaf.size * leaf.dtype.itemsize for leaf in jax.tree_util.tree_leaves(row))


def check_replay_memory(cmd, obs_size: int, action_size: int) -> None:
    """ValueError where `cmd`'s replay buffer would not fit in memory (`memory_limit`)."""
    sac_algo = getattr(cmd, "sac_algo", None)
    if sac_algo is None or getattr(cmd, "algo", None) not in ("sac", "mbpo", "ipk"):
        return
    needed = replay_bytes(sac_algo.replay_capacity, obs_size, action_size)
    limit, where = memory_limit()
    if needed > limit:
        raise ValueError(
            f"sac_algo.replay_capacity={sac_algo.replay_capacity}: the replay buffer would take "
            f"{needed:,} bytes ({obs_size}-value observations, {action_size}-value actions), more than "
            f"{where} ({limit:,} bytes); lower sac_algo.replay_capacity"
        )


def check_command(cmd) -> None:
    """Every setting of a built command checked (`check_value`), then what follows from them: the
    run's env steps within int32, its replay buffer within memory (a gymnasium env's sizes are
    known once it is made, so here at least one observation and one action value are assumed:
    `check_replay_memory` again once the env is made). ValueError naming the field."""
    for name, value, hint in leaves(cmd):
        check_value(name, value, hint)
    from ipk_jax.agents.registry import total_env_steps

    total = total_env_steps(cmd)
    if total is not None and total > INT32_MAX:
        length = "train.epochs x train.steps_per_epoch" if hasattr(cmd, "train") else "episodes x env.task_length"
        raise ValueError(
            f"{length} = {total:,} env steps: a run counts its env steps in int32, so at most {INT32_MAX:,}"
        )
    from ipk_jax.envs.continuum import ACTION_SIZE, OBS_SIZE, EnvConfig

    sizes = (OBS_SIZE, ACTION_SIZE) if isinstance(getattr(cmd, "env", None), EnvConfig) else (1, 1)
    check_replay_memory(cmd, *sizes)
