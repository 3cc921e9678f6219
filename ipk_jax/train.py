"""Command line.

  python -m ipk_jax.train sim                         IPK-MBPO (the paper's method) on the simulator
  python -m ipk_jax.train sim --algo basic            the basic controller on the simulator
  python -m ipk_jax.train sim --algo sac|mbpo         the baselines, trained end to end in JAX (MJX envs)
  python -m ipk_jax.train gym --env Pendulum-v1       SAC through the host loop on a gymnasium env
  ... --resume RUN_DIR                                continue a run from its last checkpoint

Every component has its own config dataclass; `--help` on a subcommand lists every field.
Errors in what was asked (a bad setting, an unknown env id, a run that cannot be resumed) stop
with one line on stderr and exit status 2 before anything is written; a diverged run exits 3,
Ctrl-C 130 (with the command that continues the run).
"""
from __future__ import annotations

import sys

import tyro

from ipk_jax.runs import (COMMANDS, EXIT_INTERRUPTED, RealCommand, SimCommand, fail,  # first: sets XLA's flags
                          resumed_command, run_basic, run_training)

from ipk_jax import compile_cache  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    try:
        cmd = tyro.extras.subcommand_cli_from_dict(COMMANDS, args=argv)
        if cmd.resume is not None:
            cmd = resumed_command(cmd, sys.argv[1:] if argv is None else argv)
        from ipk_jax.agents.registry import derive

        cmd = derive(cmd)  # values that follow others, checked before anything compiles
    except ValueError as err:  # config validation: say which field is wrong, before any compiling
        fail(err)
    compile_cache.enable()
    from ipk_jax.loops.epochs import TrainingDiverged

    try:
        if isinstance(cmd, RealCommand):
            from ipk_jax.robot.runner import run_real

            run_real(cmd)
        elif isinstance(cmd, SimCommand) and cmd.algo == "basic":
            run_basic(cmd)
        else:
            run_training(cmd)
    except TrainingDiverged as err:
        fail(err, 3)
    except KeyboardInterrupt:  # before a run directory was made, or in a basic run (no checkpoints)
        print("interrupted", file=sys.stderr, flush=True)
        raise SystemExit(EXIT_INTERRUPTED) from None


class _CallableModule(type(sys)):
    """`ipk_jax.train(...)` is the Python API's train (ipk_jax/api.py): the package's attribute
    `train` is this module once it is imported, so the module itself answers the call."""

    def __call__(self, *args, **kwargs):
        from ipk_jax import api

        return api.train(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule


if __name__ == "__main__":
    main()
