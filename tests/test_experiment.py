"""ipk_jax/experiment.py: the build writes nothing; the command and the prior reach the run
directory through its sink, in one place; the epoch loop's records arrive in the sink's order."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np

from ipk_jax.agents.registry import resolve
from ipk_jax.commands import GymCommand
from ipk_jax.experiment import Experiment, build, eval_key, made_env, run
from ipk_jax.loops.epochs import EpochRunner
from ipk_jax.priors import Calibration
from ipk_jax.records import read_csv_rows, to_jsonable
from ipk_jax.rundir import Prior, RunDir
from ipk_jax.sink import RunSink


def counting_runner():
    def epoch(state):
        n = state["epoch"] + 1
        return {"epoch": n, "env_steps": state["env_steps"] + 5}, {"epoch": n, "env_steps": n * 5}

    return EpochRunner(
        init=lambda key: {"epoch": jnp.int32(0), "env_steps": jnp.int32(0)},
        epoch=epoch,
        evaluate=lambda state, key: {"eval_key": jax.random.key_data(key)[-1]},
        epoch_of=lambda s: int(s["epoch"]),
        steps_per_epoch=5,
        env_steps_of=lambda s: int(s["env_steps"]),
    )


def test_the_build_writes_nothing_and_the_sink_records_the_command_and_the_prior(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cmd = resolve(GymCommand(env="Pendulum-v1"))
    experiment = build(cmd, made_env(cmd))
    assert list(tmp_path.iterdir()) == []  # nothing written while building
    table = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], np.float32)
    prior = Prior(table, Calibration(table, 2 * table), source={"source": "a test"})
    experiment = dataclasses.replace(experiment, runner=counting_runner(), epochs=2, prior=prior)
    path = tmp_path / "run"
    with RunDir(path) as run_dir:
        state = run(experiment, RunSink(run_dir, progress=False))
    assert int(state["epoch"]) == 2
    assert json.loads((path / "config.json").read_text()) == to_jsonable(cmd)  # the resolved command, as it ran
    saved = json.loads((path / "prior.json").read_text())
    assert saved == {"table": table.tolist(), "response": (2 * table).tolist(), "source": "a test"}
    rows = read_csv_rows(path / "metrics.csv")
    assert [r["env_steps"] for r in rows] == [5, 10]
    # each epoch's evaluation draws the routes of `eval_key(seed, epoch)`
    expected = [float(jax.random.key_data(eval_key(cmd.run.seed, e))[-1]) for e in (0, 1)]
    assert [r["eval_key"] for r in rows] == expected
    assert sorted(p.name for p in (path / "checkpoints").iterdir() if p.name.isdigit()) == ["1", "2"]


def test_a_run_read_from_a_prior_file_copies_it_and_a_resumed_one_keeps_its_own(tmp_path):
    given = tmp_path / "given.json"
    given.write_text(json.dumps({"table": [[1, 0], [0, 1], [-1, 0], [0, -1]], "note": "measured on the rig"}))
    first = tmp_path / "first"
    experiment = Experiment("test", counting_runner(), 1, 0, prior=Prior(np.eye(4, 2), path=given))
    with RunDir(first) as run_dir:
        run(experiment, RunSink(run_dir, progress=False))
    assert (first / "prior.json").read_text() == given.read_text()
    given.write_text("{}")  # the resumed run reads and writes only its own
    resumed = dataclasses.replace(experiment, epochs=2, resume=True, prior=Prior(np.eye(4, 2)))
    with RunDir(first) as run_dir:
        run(resumed, RunSink(run_dir, progress=False))
    assert "measured on the rig" in (first / "prior.json").read_text()
    assert [r["epoch"] for r in read_csv_rows(first / "metrics.csv")] == [1, 2]
