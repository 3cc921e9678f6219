"""Command line.

  python -m ipk_jax.train sim                         IPK-MBPO (the paper's method) on the simulator
  python -m ipk_jax.train sim --algo basic            the basic controller on the simulator
  python -m ipk_jax.train sim --algo sac|mbpo         the baselines, trained end to end in JAX (MJX envs)
  python -m ipk_jax.train gym --env Pendulum-v1       SAC through the host loop on a gymnasium env
  ... --resume RUN_DIR                                continue a run from its last checkpoint
  python -m ipk_jax.train sim --config FILE [flags]   a run's config.json (or the same as YAML) as the
                                                      settings; the flags given beside it override it

Every component has its own config dataclass; `--help` on a subcommand lists every field.
Errors in what was asked (a bad setting, an unknown env id, a run that cannot be resumed) stop
with one line on stderr and exit status 2 before anything is written; a diverged run exits 3,
Ctrl-C 130, SIGTERM 143 and SIGHUP 129 (each keeps the last finished epoch and prints the command
that continues the run).
"""

from __future__ import annotations

import sys

import tyro

from ipk_jax import compile_cache
from ipk_jax.exits import DIVERGED, UserError, fail
from ipk_jax.runs import COMMANDS, RECORD_ERRORS, execute, interrupted_status, prepared


def read_config(path: str, cls: type):
    """The `cls` command a config file holds: JSON as `config.json` saves it, or the same as YAML
    (.yaml/.yml). ValueError naming the file for one that is missing, unreadable or another command's."""
    from ipk_jax import validate
    from ipk_jax.agents.registry import followers_left_to_follow
    from ipk_jax.records import from_jsonable

    data = validate.config_file(path)
    for key in ("resume", "init_from"):  # where a run came from, not a setting of a new one
        data.pop(key, None)
    try:
        validate.check_data(cls, data)  # each value's type and range, before a config is built from it
        return from_jsonable(cls, followers_left_to_follow(data))
    except validate.UnknownSetting as err:
        raise ValueError(f"--config {path}: not a config of this command ({err})") from None
    except (ValueError, TypeError) as err:  # a value its field cannot hold, or the config's own checks
        raise ValueError(f"--config {path}: {err}") from None


def parse_command(argv: list[str] | None = None):
    """The command the command line asks for; with `--config FILE` the file's settings are the
    defaults that the other flags override."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--config" in argv and argv and argv[0] in COMMANDS:
        i = argv.index("--config")
        if i + 1 >= len(argv):
            raise ValueError("--config needs a file: a run's config.json, or the same as YAML")
        path, rest = argv[i + 1], argv[1:i] + argv[i + 2 :]
        if "--resume" in rest:
            raise ValueError("--config and --resume: a resumed run keeps its own saved config; give one of them")
        cls = COMMANDS[argv[0]]
        return tyro.cli(cls, args=rest, default=read_config(path, cls))
    return tyro.extras.subcommand_cli_from_dict(COMMANDS, args=argv)


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else list(argv)
    # before JAX starts its backend (validation reads the device's memory); a robot process dispatches synchronously
    compile_cache.configure_xla_flags(robot=args[:1] == ["real"])
    try:
        cmd, env = prepared(parse_command(args), args)
    except ValueError as err:  # config validation: say which field is wrong, before any compiling
        fail(err)
    compile_cache.enable()
    from ipk_jax.loops.epochs import TrainingDiverged

    try:
        execute(cmd, env)
    except TrainingDiverged as err:
        fail(err, DIVERGED)
    except (UserError, *RECORD_ERRORS) as err:  # a damaged prior.json or every checkpoint, met once the run reads them
        fail(err)
    except KeyboardInterrupt as err:  # before a run directory was made, or in a basic run (no checkpoints)
        print("interrupted", file=sys.stderr, flush=True)
        raise SystemExit(interrupted_status(err)) from None


class _CallableModule(type(sys)):
    """`ipk_jax.train(...)` is the Python API's train (ipk_jax/api.py): the package's attribute
    `train` is this module once it is imported, so the module itself answers the call."""

    def __call__(self, *args, **kwargs):
        from ipk_jax import api

        return api.train(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule


if __name__ == "__main__":
    main()
