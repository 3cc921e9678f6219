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
with one line on stderr and exit status 2 before anything is written (a misspelt command or option
gets the closest one); a diverged run exits 3, Ctrl-C 130, SIGTERM 143 and SIGHUP 129 (each keeps
the last finished epoch and prints the command that continues the run). Ctrl-C is answered at once
with what will happen (`stopping: the epoch under way ends in about N s and is dropped`), a
simulator run stops within seconds (its epoch runs in parts), and a second Ctrl-C stops at once.
`--verbose` also shows the checkpoint library's (orbax's) own logs.
"""

from __future__ import annotations

import contextlib
import os
import sys
from typing import NoReturn

from ipk_jax.exits import DIVERGED, UserError, fail
from ipk_jax.stops import STOP_SIGNALS, exit_status, signum_of, stop_signals, stopped_by

STOP_STATUSES = tuple(exit_status(signum) for signum in STOP_SIGNALS)  # 130, 143, 129

# The rest is imported by `main` once the stop signals are taken (importing JAX and the trainers
# takes seconds; a signal meanwhile is answered with one line), and by the functions that use it.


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


PROG = "python -m ipk_jax.train"


def _setting(argument) -> str:
    """The dotted setting a parser argument sets, as the other errors name it ("train.epochs")."""
    return argument.lowered.name_or_flags[-1].lstrip("-").replace("-", "_")


def _flag(argument) -> str:
    return "/".join(argument.lowered.name_or_flags)


def command_flags(cls) -> list[str]:
    """Every option of the command `cls` as its command line spells it (`--train.epochs`,
    `--run.no-progress`, `--config`)."""
    from ipk_jax import validate

    flags = ["--help", "--config", VERBOSE]
    for name, value, hint in validate.leaves(cls()):
        flags.append("--" + name.replace("_", "-"))
        if hint is bool:
            group, _, last = name.rpartition(".")
            flags.append("--" + (group + "." if group else "") + "no-" + last.replace("_", "-"))
    return flags


def did_you_mean(token: str, names) -> str:
    """ " (did you mean X?)" for the name of `names` closest to `token` (difflib), or ""."""
    import difflib

    close = difflib.get_close_matches(token, list(names), n=1, cutoff=0.6)
    return f" (did you mean {close[0]}?)" if close else ""


def unrecognized(tokens: list[str], argv: list[str]) -> str:
    """The line for command-line tokens no parser took: the closest command or option, and the
    `--help` that lists the command's options."""
    from ipk_jax.runs import COMMANDS

    given = " ".join(tokens)
    name = argv[0] if argv else None
    if name not in COMMANDS:  # a misspelt command
        return f"unrecognized {given}{did_you_mean(tokens[0], COMMANDS)}; the commands are {', '.join(COMMANDS)} (see `{PROG} --help`)"
    flag = next((t.partition("=")[0] for t in tokens if t.startswith("--")), None)
    hint = did_you_mean(flag, command_flags(COMMANDS[name])) if flag else ""
    return f"unrecognized {given}{hint}; `{PROG} {name} --help` lists its options"


def parse_error(event, argv: list[str] = ()) -> str | None:
    """One line for a parse failure of tyro's (an event of its `tyro._errors` hook) on the command
    line `argv`, naming the setting and what it takes, or None to leave the failure to tyro's own box."""
    from tyro import _errors as events

    if isinstance(event, events.InvalidChoice):
        return f"{_setting(event.argument)}={event.value!r}: must be one of {list(event.choices)}"
    if isinstance(event, events.InstantiationFailure):  # a value its type cannot read, or a config's own check
        for words, wanted in (("invalid literal for int()", "an integer"), ("convert string to float", "a number")):
            if event.argument is not None and words in event.message:
                return f"{_setting(event.argument)}={event.message.rpartition(': ')[2]}: must be {wanted}"
        where = "" if event.argument is None else f"{_setting(event.argument)}: "
        return where + event.message
    if isinstance(event, events.BadValue):
        return f"{_flag(event.argument)} " + (
            "needs a value" if event.offending_value is None else f"takes no value, got {event.offending_value!r}"
        )
    if isinstance(event, events.MissingArgs):
        return "missing " + ", ".join(a.arg.display_name() for a in event.missing_arguments)
    if isinstance(event, events.UnrecognizedArgs):
        return unrecognized(event.tokens, list(argv))
    if isinstance(event, events.MissingSubcommand):
        names = event.subcommand_spec.parser_from_name
        given = f"{event.found_token!r} is not a command" if event.found_token else "no command given"
        close = did_you_mean(event.found_token, names) if event.found_token else ""
        return f"{given}{close}; the commands are {', '.join(names)} (see `{PROG} --help`)"
    return None


@contextlib.contextmanager
def one_line_parse_errors(argv: list[str] = ()):
    """Inside, tyro's parse failures of the command line `argv` raise ValueError with one line
    (`parse_error`) instead of printing a box; where this tyro has no hook for them, its boxes stay."""
    import tyro

    hook = getattr(getattr(tyro, "_errors", None), "on_parse_error", None)
    if hook is None:
        yield
        return

    def raise_one_line(event):
        line = parse_error(event, argv)
        if line is not None:
            raise ValueError(line.replace("__tyro-dummy-inner__.", "").replace("__tyro_dummy_inner__.", ""))

    with hook(raise_one_line):
        yield


def parse_command(argv: list[str] | None = None):
    """The command the command line asks for; with `--config FILE` the file's settings are the
    defaults that the other flags override. ValueError (one line) for what it cannot parse."""
    import tyro

    from ipk_jax.runs import COMMANDS

    argv = list(sys.argv[1:] if argv is None else argv)
    if "--config" in argv and argv and argv[0] in COMMANDS:
        i = argv.index("--config")
        if i + 1 >= len(argv):
            raise ValueError("--config needs a file: a run's config.json, or the same as YAML")
        path, rest = argv[i + 1], argv[1:i] + argv[i + 2 :]
        if "--resume" in rest:
            raise ValueError("--config and --resume: a resumed run keeps its own saved config; give one of them")
        cls = COMMANDS[argv[0]]
        default = read_config(path, cls)
        with one_line_parse_errors(argv):
            return tyro.cli(cls, args=rest, default=default, prog=f"{PROG} {argv[0]}")
    with one_line_parse_errors(argv):
        return tyro.extras.subcommand_cli_from_dict(COMMANDS, args=argv, prog=PROG, description=DESCRIPTION)


VERBOSE = "--verbose"
DESCRIPTION = (
    "Train on the simulator (sim), a gymnasium env (gym) or the robot (real). "
    f"{VERBOSE}, anywhere on the line: also show the checkpoint library's (orbax's) own logs and errors."
)


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else list(argv)
    # From the start: a stop signal while the modules load or the command is read and checked
    # ends the command with one line (nothing is written by then).
    with stop_signals() as stops:
        checked = False
        try:
            with stops.exiting(lambda signum: f"{stopped_by(signum)}; nothing was written"):
                cmd, env = _checked_command(args)
                stops.check()  # one that came while the command was read and checked
            checked = True
            _run(cmd, env, stops)
        except KeyboardInterrupt as err:  # before a run directory was made, or in a basic run (no checkpoints)
            stops.take()
            said = stopped_by(signum_of(err)) + ("" if checked else "; nothing was written")
            print(said, file=sys.stderr, flush=True)
            raise SystemExit(exit_status(signum_of(err))) from None


def _checked_command(args: list[str]):
    """(command, env) of the command line `args`, checked before anything is written (`prepared`);
    a bad one ends with one line and status 2."""
    from ipk_jax import checkpoint, compile_cache

    if VERBOSE in args:  # how much is shown, not a setting of the run
        args.remove(VERBOSE)
        checkpoint.show_library_logs()
    # before JAX starts its backend (validation reads the device's memory); a robot process dispatches synchronously
    compile_cache.configure_xla_flags(robot=args[:1] == ["real"])
    from ipk_jax.runs import prepared

    try:
        return prepared(parse_command(args), args)
    except ValueError as err:  # config validation: say which field is wrong, before any compiling
        fail(err)


def _run(cmd, env, stops) -> None:
    """Run a checked command; a diverged run, a damaged record or what cannot be done ends with one line."""
    from ipk_jax import compile_cache
    from ipk_jax.commands import SimCommand
    from ipk_jax.loops.epochs import TrainingDiverged
    from ipk_jax.runs import RECORD_ERRORS, execute

    basic = isinstance(cmd, SimCommand) and cmd.algo == "basic"  # episodes without checkpoints: cut anywhere
    try:
        compile_cache.enable()  # a cache that is not a directory only this user can write: one line
        with stops.cuttable() if basic else contextlib.nullcontext():
            execute(cmd, env)
    except TrainingDiverged as err:
        fail(err, DIVERGED)
    except RECORD_ERRORS as err:  # a damaged prior.json or every checkpoint, met once the run reads them
        fail(f"--resume {cmd.resume}: {err}" if cmd.resume is not None else err)  # as the resume's checks
    except UserError as err:
        fail(err)


def __getattr__(name: str):
    if name == "COMMANDS":  # the commands of the command line, loaded on first use
        from ipk_jax.runs import COMMANDS

        return COMMANDS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class _CallableModule(type(sys)):
    """`ipk_jax.train(...)` is the Python API's train (ipk_jax/api.py): the package's attribute
    `train` is this module once it is imported, so the module itself answers the call."""

    def __call__(self, *args, **kwargs):
        from ipk_jax import api

        return api.train(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule


def exit_at_once(code: int) -> NoReturn:
    """End the process with status `code` now, its output flushed, without tearing down what the
    run built: its compiled programs, its state's buffers and a garbage collection of every object
    (5-10 s after a stop of the default `train sim` on 2 cores, more than the stop itself took).
    Only after a stop, whose records are all written and closed by then."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    try:
        main()
    except SystemExit as stop:  # its traceback keeps the run's objects alive until the exit
        if stop.code in STOP_STATUSES:
            exit_at_once(stop.code)
        raise
