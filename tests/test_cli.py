"""The command line as a user runs it: subprocesses (compiled programs come from the shared cache),
and the same entry point called in-process, where it can share the session's compiled env step.
Subprocess runs that compile something are slow tests; each has an in-process twin here."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import pytest

TINY_SAC = [
    "--sac.hidden",
    "32",
    "32",
    "--sac.batch-size",
    "16",
    "--sac-algo.replay-capacity",
    "256",
    "--sac-algo.initial-exploration",
    "8",
    "--sac-algo.learning-starts",
    "8",
    "--sac-algo.updates-per-step",
    "2",
    "--train.steps-per-epoch",
    "16",
    "--train.num-envs",
    "2",
    "--train.eval-episodes",
    "0",
]  # the configuration of tests/test_trainer.py's simulator runs (-m slow), so the epoch program is cached once


def train(*args, timeout=900):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run(
        [sys.executable, "-m", "ipk_jax.train", *args], capture_output=True, text=True, timeout=timeout, env=env
    )


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_help_lists_every_component():
    out = train("sim", "--help")
    assert out.returncode == 0
    for field in (
        "--env.mode",
        "--env.substeps",
        "--sac.gamma",
        "--sac-algo.updates-per-step",
        "--train.steps-per-epoch",
        "--prior.drive-steps",
        "--run.seed",
        "--resume",
    ):
        assert field in out.stdout, field


BAD_INPUT = [
    (["sim", "--env.task-length", "0"], "env.task_length"),
    (["sim", "--sac.gamma", "1.5"], "gamma"),
    (["sim", "--algo", "sac", "--train.steps-per-epoch", "10", "--train.num-envs", "3"], "train.steps_per_epoch"),
    (["gym", "--env", "NoSuchEnv-v9"], "NoSuchEnv-v9"),
]


# One subprocess case by default (a process start costs seconds); the in-process test below runs all.
@pytest.mark.parametrize(
    "args,field", [pytest.param(*case, marks=() if i == 0 else pytest.mark.slow) for i, case in enumerate(BAD_INPUT)]
)
def test_bad_input_fails_fast_naming_the_field(args, field, tmp_path):
    out = train(*args, "--run.root", str(tmp_path), timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert field in out.stderr
    assert "compiling" not in out.stdout


@pytest.mark.parametrize("args,field", BAD_INPUT)
def test_bad_input_fails_fast_naming_the_field_in_process(args, field, tmp_path, capsys):
    from ipk_jax.train import main

    # Every one is a clear message and exit status 2, never an exception's traceback.
    with pytest.raises(SystemExit) as failure:
        main([*args, "--run.root", str(tmp_path)])
    assert failure.value.code == 2
    out = capsys.readouterr()
    assert field in out.err and "Traceback" not in out.err
    assert not any(tmp_path.iterdir())  # nothing written
    assert "compiling" not in out.out


@pytest.mark.parametrize(
    "args,line",
    [
        (["simm"], "unrecognized simm (did you mean sim?); the commands are sim, gym, real"),
        (["sim", "--train.epoch", "2"], "unrecognized --train.epoch 2 (did you mean --train.epochs?); "),
        (["gym", "--sac-algo.update-per-step=1"], "(did you mean --sac-algo.updates-per-step?); "),
        (["sim", "--run.no-progres"], "unrecognized --run.no-progres (did you mean --run.no-progress?); "),
        (["real", "--camra", "0"], "unrecognized --camra 0 (did you mean --camera?); "),
        (["sim", "--nothing-like-it"], "unrecognized --nothing-like-it; "),
    ],
)
def test_a_misspelt_command_or_option_is_answered_with_the_closest_one(args, line, capsys):
    """One line naming the closest command or option (difflib), and for an option the `--help`
    of its command (which lists it; the top-level one lists none)."""
    from ipk_jax.train import main

    with pytest.raises(SystemExit) as failure:
        main(args)
    err = capsys.readouterr().err
    assert failure.value.code == 2 and err.count("\n") == 1 and line in err, err
    helps = "`python -m ipk_jax.train --help`" if args[0] == "simm" else f"`python -m ipk_jax.train {args[0]} --help`"
    assert helps in err, err


def check_basic_run(run, stdout, episodes: int = 2):
    rows_ = rows(run / "episodes.csv")
    assert len(rows_) == episodes and all(1 <= int(r["task_length"]) <= 300 for r in rows_)
    prior = json.loads((run / "prior.json").read_text())
    assert len(prior["table"]) == 4
    assert "mean return" in stdout


@pytest.mark.slow  # the same job in-process below
def test_basic_controller_main_job_writes_episodes(tmp_path):
    out = train("sim", "--algo", "basic", "--run.episodes", "2", "--run.dir", str(tmp_path / "basic"))
    assert out.returncode == 0, out.stderr[-3000:]
    check_basic_run(tmp_path / "basic", out.stdout)


def test_basic_controller_main_job_writes_episodes_in_process(tmp_path, env, capsys, monkeypatch):
    """`main` as the command line calls it; the job's env is the session's (same config), so its
    step is the program the other tests compile."""
    import ipk_jax.envs
    from ipk_jax.train import main

    made = []

    def shared_env(config):
        assert config == env.config
        made.append(config)
        return env

    monkeypatch.setattr(ipk_jax.envs, "ContinuumEnv", shared_env)
    main(["sim", "--algo", "basic", "--run.episodes", "1", "--run.dir", str(tmp_path / "basic")])
    assert made, "the job did not build its env through ipk_jax.envs.ContinuumEnv"
    check_basic_run(tmp_path / "basic", capsys.readouterr().out, episodes=1)  # two: the slow test above


@pytest.mark.slow  # resume equality itself is tested in-process in test_trainer.py
def test_sac_on_the_simulator_runs_an_epoch_and_resumes(tmp_path):
    run = tmp_path / "sac"
    out = train("sim", "--algo", "sac", *TINY_SAC, "--train.epochs", "1", "--run.dir", str(run))
    assert out.returncode == 0, out.stderr[-3000:]
    assert len(rows(run / "metrics.csv")) == 1
    for name in ("config.json", "returns.png", "checkpoints"):
        assert (run / name).exists(), name
    assert any(p.name.startswith("events") for p in (run / "tb").rglob("*"))
    out = train("sim", "--resume", str(run), "--train.epochs", "2")
    assert out.returncode == 0, out.stderr[-3000:]
    metrics = rows(run / "metrics.csv")
    assert [int(float(r["epoch"])) for r in metrics] == [1, 2]


TINY_IPK = TINY_SAC + [
    "--ensemble.members",
    "3",
    "--ensemble.elites",
    "2",
    "--ensemble.hidden",
    "32",
    "32",
    "--ensemble.max-epochs",
    "3",
    "--mbpo.model-train-freq",
    "8",
    "--mbpo.rollout-length",
    "2",
    "--mbpo.rollout-batch",
    "8",
    "--mbpo.epoch-length",
    "16",
]


@pytest.mark.slow  # compiles the whole IPK epoch (about 2 minutes on 2 cores)
def test_default_main_job_trains_ipk_on_the_simulator(tmp_path):
    run = tmp_path / "ipk"
    out = train("sim", *TINY_IPK, "--train.epochs", "2", "--run.dir", str(run))
    assert out.returncode == 0, out.stderr[-3000:]
    config = json.loads((run / "config.json").read_text())
    assert config["algo"] == "ipk"
    prior = json.loads((run / "prior.json").read_text())
    assert len(prior["table"]) == 4
    metrics = rows(run / "metrics.csv")
    assert [int(float(r["epoch"])) for r in metrics] == [1, 2]
    last = metrics[-1]
    for name in ("kl", "zeta_bas", "mbpo_share", "model_holdout_loss", "train_task_length", "mu_hat"):
        assert last[name] != "", name
    assert 0.0 <= float(last["zeta_bas"]) <= 1.0


def test_a_config_file_gives_the_settings_and_flags_override_it(tmp_path):
    import dataclasses

    import yaml

    from ipk_jax.commands import SimCommand
    from ipk_jax.records import to_jsonable
    from ipk_jax.train import parse_command

    saved = SimCommand(algo="sac")
    saved = dataclasses.replace(
        saved,
        sac=dataclasses.replace(saved.sac, gamma=0.9, hidden=(32, 32)),
        train=dataclasses.replace(saved.train, epochs=3),
    )
    as_json, as_yaml = tmp_path / "config.json", tmp_path / "run.yaml"
    as_json.write_text(json.dumps(to_jsonable(saved)))  # as a run directory saves it
    as_yaml.write_text(yaml.safe_dump(to_jsonable(saved)))
    for path in (as_json, as_yaml):
        assert parse_command(["sim", "--config", str(path)]) == saved  # the round trip
        changed = parse_command(["sim", "--config", str(path), "--train.epochs", "7", "--sac.gamma", "0.95"])
        assert (changed.train.epochs, changed.sac.gamma, changed.sac.hidden, changed.algo) == (7, 0.95, (32, 32), "sac")


def test_a_bad_config_file_is_one_line_before_anything_is_written(tmp_path, capsys):
    from ipk_jax.commands import GymCommand
    from ipk_jax.records import to_jsonable
    from ipk_jax.train import main

    (tmp_path / "gym.json").write_text(json.dumps(to_jsonable(GymCommand())))
    (tmp_path / "broken.json").write_text("{not json")
    root = tmp_path / "runs"
    for args, message in (
        (["--config", str(tmp_path / "missing.json")], "missing.json: unreadable"),
        (["--config", str(tmp_path / "broken.json")], "broken.json: unreadable"),
        (["--config", str(tmp_path / "gym.json")], "gym.json: not a config of this command"),
        (["--config", str(tmp_path / "gym.json"), "--resume", str(tmp_path)], "--config and --resume"),
    ):
        with pytest.raises(SystemExit) as stop:
            main(["sim", *args, "--run.root", str(root)])
        err = capsys.readouterr().err
        assert stop.value.code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not root.exists()


# The settings a resolved command may leave None: None there means "none" or "off", not a default.
# distance_weight: the mode's c_h (the modes' definition); weight_decay: MBPO's ramp over the layers.
NONE_MEANS_NONE = {
    "prior.table",
    "resume",
    "mbpo.rollout_schedule",
    "ensemble.max_steps_per_epoch",
    "ensemble.weight_decay",
    "env.reward.distance_weight",
}


def null_settings(data: dict, prefix: str = "") -> set[str]:
    out = set()
    for key, value in data.items():
        if isinstance(value, dict):
            out |= null_settings(value, f"{prefix}{key}.")
        elif value is None:
            out.add(prefix + key)
    return out


def test_a_default_run_saves_what_it_runs_and_keeps_it_when_a_default_changes(tmp_path, monkeypatch, capsys):
    import jax.numpy as jnp

    from ipk_jax import experiment, resume, runs
    from ipk_jax.agents import registry
    from ipk_jax.commands import SimCommand
    from ipk_jax.loops.epochs import EpochRunner
    from ipk_jax.train import main, parse_command

    def stop_in_the_first_epoch(cmd, env, table=None):  # the sink records config.json before it
        def epoch(state):
            raise KeyboardInterrupt

        return EpochRunner(
            init=lambda key: {"epoch": jnp.int32(0), "env_steps": jnp.int32(0)},
            epoch=epoch,
            evaluate=None,
            epoch_of=lambda s: int(s["epoch"]),
            steps_per_epoch=1,
            env_steps_of=lambda s: int(s["env_steps"]),
        )

    monkeypatch.setattr(experiment, "sim_epoch_runner", stop_in_the_first_epoch)
    run = tmp_path / "run"
    with pytest.raises(SystemExit):
        main(["sim", "--run.dir", str(run)])
    saved = json.loads((run / "config.json").read_text())
    unused = {s for s in null_settings(saved) if s.startswith("pilco")}  # an ipk run has no PILCO
    assert null_settings(saved) - unused <= NONE_MEANS_NONE
    assert (
        saved["sac"]["target_entropy"],
        saved["sac"]["critic_layer_norm"],
        saved["sac_algo"]["updates_per_step"],
        saved["mbpo"]["rollout_length"],
        saved["mbpo"]["real_ratio"],
    ) == (-2.0, True, 5, 20, 0.05)

    monkeypatch.setattr(registry, "IPK_TARGET_ENTROPY", -3.0)  # defaults changed in code, after the run
    monkeypatch.setattr(registry, "MODEL_BASED_UPDATES", 7)
    fresh = registry.resolve(SimCommand())
    assert (fresh.sac.target_entropy, fresh.sac_algo.updates_per_step) == (-3.0, 7)
    _, old = resume.saved_command(run, runs.COMMANDS)  # what --resume reads back
    from_file = parse_command(["sim", "--config", str(run / "config.json")])
    for cmd in (registry.resolve(old), registry.resolve(from_file)):
        assert (cmd.sac.target_entropy, cmd.sac_algo.updates_per_step) == (-2.0, 5)
    # a saved run's values that follow another setting follow it when that setting is changed
    other = registry.resolve(
        parse_command(
            ["sim", "--config", str(run / "config.json"), "--env.mode", "distance", "--train.steps-per-epoch", "500"]
        )
    )
    assert (other.env.distance_weight, other.mbpo.epoch_length) == (0.5, 500)  # epoch_length follows
