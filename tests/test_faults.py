"""The fault-injection suite: damaged checkpoints (bit flips, truncation, deleted files), the NaN
stop on a resumed run, settings that would do nothing, two writers on one run directory, names
that would leave --run.root, bad gym env ids, `--resume` of another command's run / of a run
without checkpoint / with flags it would ignore / with a lost metrics.csv, Ctrl-C, the firmware
and the detector on bad input, protocol fuzzing (random frames, valid-CRC random payloads,
replays), the watchdog's timing and over-range episodes through the pty firmware. Everything here
is cheap: small pytrees, a fake epoch runner, a stub robot and camera (no MJX), CLI validation
that stops before anything compiles."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import re
import shutil
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct
from toy import run_epochs

from ipk_jax import checkpoint as ckpt
from ipk_jax.loops.epochs import EpochRunner, TrainingDiverged
from ipk_jax.rundir import CHECKPOINTS, RunDir

# ------------------------------------------------------------------------------ checkpoints


def small_state(seed: int = 0) -> dict:
    k1, k2 = jax.random.split(jax.random.key(seed))
    return {
        "w": jax.random.normal(k1, (32, 32), jnp.float32),  # incompressible: a flipped bit stays a value
        "key": k2,
        "count": jnp.int32(seed),
        "empty": jnp.zeros((0, 2), jnp.float32),
    }


def two_steps(directory: pathlib.Path) -> None:
    ckpt.save(directory, 1, small_state(1), {"epoch": 1})
    ckpt.save(directory, 2, small_state(2), {"epoch": 2})


def data_file(step_dir: pathlib.Path) -> pathlib.Path:
    """The largest file under state/: the one that holds the array bytes."""
    files = [p for p in (step_dir / "state").rglob("*") if p.is_file()]
    return max(files, key=lambda p: p.stat().st_size)


def flip_bit(path: pathlib.Path, at: float = 0.5) -> None:
    data = bytearray(path.read_bytes())
    data[int(len(data) * at)] ^= 0x08
    path.write_bytes(bytes(data))


def truncate(path: pathlib.Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])


FAULTS = {
    # name: (damage, words the message must contain)
    "bit flip in the data file": (lambda d: flip_bit(data_file(d)), "does not match its checksum"),
    "truncated data file": (lambda d: truncate(data_file(d)), "state/ unreadable"),
    "bit flip in manifest.json": (lambda d: flip_bit(d / "manifest.json"), "manifest.json"),
    "truncated manifest.json": (lambda d: truncate(d / "manifest.json"), "manifest.json"),
    "bit flip in metadata.json": (lambda d: flip_bit(d / "metadata.json", 0.1), "metadata.json"),
    "deleted metadata.json": (lambda d: (d / "metadata.json").unlink(), "metadata.json unreadable"),
    "deleted state/": (lambda d: shutil.rmtree(d / "state"), "state/ is missing"),
    "garbled COMMITTED": (lambda d: flip_bit(d / "COMMITTED", 0.6), "COMMITTED"),
}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_damaged_newest_step_falls_back_to_the_previous_one(tmp_path, capsys, fault):
    two_steps(tmp_path)
    damage, words = FAULTS[fault]
    damage(tmp_path / "2")
    state, meta = ckpt.restore(tmp_path, small_state(9))
    assert meta == {"epoch": 1}
    assert np.array_equal(np.asarray(state["w"]), np.asarray(small_state(1)["w"]))
    err = capsys.readouterr().err
    assert f"checkpoint step 2 in {tmp_path} is damaged" in err and words in err, err
    assert "using checkpoint step 1" in err
    with pytest.raises(ckpt.CheckpointCorruptError, match="step 2"):
        ckpt.verify(tmp_path, 2)
    assert ckpt.intact_steps(tmp_path) == [1]


def test_flipped_data_bit_is_caught_by_the_checksum_not_by_luck(tmp_path):
    """Without checksums the flipped file reads back as a different, plausible array."""
    two_steps(tmp_path)
    flip_bit(data_file(tmp_path / "2"))
    manifest = json.loads((tmp_path / "2" / "manifest.json").read_text())
    values = ckpt._load_arrays(tmp_path, 2, manifest["leaves"], verified=False)  # orbax alone
    assert not np.array_equal(values[0], np.asarray(small_state(2)["w"]))  # silently wrong
    with pytest.raises(ckpt.CheckpointCorruptError, match=r"leaf \['w'\] does not match its checksum"):
        ckpt._load_arrays(tmp_path, 2, manifest["leaves"], verified=True)


def test_every_step_damaged_is_a_clear_error(tmp_path, capsys):
    two_steps(tmp_path)
    flip_bit(data_file(tmp_path / "2"))
    (tmp_path / "1" / "metadata.json").unlink()
    with pytest.raises(ckpt.CheckpointCorruptError, match="no intact checkpoint") as info:
        ckpt.restore(tmp_path, small_state())
    assert "step 2" in str(info.value) and "step 1" in str(info.value)


def test_a_requested_damaged_step_is_refused_not_replaced(tmp_path):
    two_steps(tmp_path)
    truncate(data_file(tmp_path / "1"))
    with pytest.raises(ckpt.CheckpointCorruptError, match="step 1"):
        ckpt.restore(tmp_path, small_state(), step=1)
    assert ckpt.restore(tmp_path, small_state(), step=2)[1] == {"epoch": 2}


def test_read_metadata_checks_its_checksum(tmp_path, capsys):
    two_steps(tmp_path)
    meta = tmp_path / "2" / "metadata.json"
    meta.write_text(meta.read_text().replace("2", "7"))  # a plausible edit, still valid JSON
    assert ckpt.read_metadata(tmp_path) == {"epoch": 1}
    assert "step 2" in capsys.readouterr().err
    with pytest.raises(ckpt.CheckpointCorruptError, match="metadata.json does not match"):
        ckpt.read_metadata(tmp_path, 2)


def late_loop_error() -> None:
    """What orbax's threads leave after a failed read or write: a TensorStore callback reaching the
    asyncio loop orbax closed, an error Python can only report as unraisable."""
    import asyncio

    loop = asyncio.new_event_loop()
    loop.close()

    class Callback:
        def __del__(self):
            loop.call_soon_threadsafe(print)

    Callback()


@pytest.mark.parametrize("verbose", [False, True])
def test_orbax_logs_and_late_errors_reach_stderr_only_with_verbose(tmp_path, capsys, caplog, monkeypatch, verbose):
    import sys

    from absl import logging as absl_logging

    monkeypatch.setattr(ckpt, "_library_logs", verbose)
    reported = []
    monkeypatch.setattr(sys, "unraisablehook", reported.append)  # where Python prints them, on stderr
    two_steps(tmp_path)
    truncate(tmp_path / "2" / "state" / "manifest.ocdbt")
    assert ckpt.restore(tmp_path, small_state(9))[1] == {"epoch": 1}
    late_loop_error()  # as a damaged manifest.ocdbt leaves (30-80 of them, depending on the threads' timing)
    absl_logging.error("[thread=np_type_handler] _SignalingThread.run() raised an exception")  # as orbax logs
    err = capsys.readouterr().err.splitlines()
    assert (
        err[0].startswith(f"warning: checkpoint step 2 in {tmp_path} is damaged: state/ unreadable") and len(err) == 2
    )
    # with verbose the one above at least (orbax's own come with its threads' timing), else none
    assert {str(u.exc_value) for u in reported} == ({"Event loop is closed"} if verbose else set())
    assert [r.getMessage() for r in caplog.records if r.name == "absl"] == (
        ["[thread=np_type_handler] _SignalingThread.run() raised an exception"] if verbose else []
    )


def test_verbose_on_the_command_line_shows_orbax_logs(capsys, monkeypatch):
    monkeypatch.setattr(ckpt, "_library_logs", False)
    code, _, err = main_exit(capsys, "gym", "--verbose", "--train.epochs", "0")
    assert code == 2 and err == "error: train.epochs must be >= 1, got 0\n" and ckpt._library_logs


def test_template_mismatch_is_not_mistaken_for_damage(tmp_path):
    two_steps(tmp_path)
    with pytest.raises(ckpt.CheckpointMismatchError, match=r"\['w'\]"):
        ckpt.restore(tmp_path, {**small_state(), "w": jnp.zeros((2, 2))})


def test_format_1_checkpoint_restores_with_a_warning(tmp_path, capsys):
    ckpt.save(tmp_path, 3, small_state(3), {"epoch": 3})
    folder = tmp_path / "3"
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["format_version"] = 1
    for entry in manifest["leaves"]:
        del entry["sha256"]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    (folder / "COMMITTED").write_text("3\n")
    state, meta = ckpt.restore(tmp_path, small_state())
    assert meta == {"epoch": 3} and int(state["count"]) == 3
    assert "no checksums" in capsys.readouterr().err
    with pytest.raises(ckpt.CheckpointCorruptError, match="cannot be verified"):
        ckpt.verify(tmp_path, 3)


# ------------------------------------------------------------------ the epoch loop around it


def fake_runner(nan_at: int | None = None, interrupt_at: int | None = None) -> EpochRunner:
    """An epoch runner over a tiny pytree; epoch `nan_at` (1-based) poisons the parameters,
    epoch `interrupt_at` raises KeyboardInterrupt."""

    def init(key):
        return {"w": jax.random.normal(key, (8,)), "epoch": jnp.int32(0), "env_steps": jnp.int32(0)}

    def epoch(state):
        n = int(state["epoch"]) + 1
        if n == interrupt_at:
            raise KeyboardInterrupt
        w = state["w"] * jnp.nan if n == nan_at else state["w"] + 1.0
        new = {"w": w, "epoch": jnp.int32(n), "env_steps": state["env_steps"] + 10}
        return new, {"epoch": n, "env_steps": n * 10, "critic_loss": 0.5, "update_steps": 1.0}

    return EpochRunner(
        init=init,
        epoch=epoch,
        evaluate=None,
        epoch_of=lambda s: int(s["epoch"]),
        steps_per_epoch=10,
        params_of=lambda s: s["w"],
        env_steps_of=lambda s: int(s["env_steps"]),
    )


def test_an_epoch_in_parts_is_one_calls_bit_for_bit_and_stops_between_parts(capsys):
    """A sim run's epoch is dispatched in parts (`PartedEpoch`, here on the toy env): the state and
    metrics are one call's bit for bit (exploration, then learning), and a stop signal that comes
    in a part is acted on as it ends, before the next one starts."""
    import os
    import signal

    from toy import ToyEnv

    from ipk_jax.agents.registry import with_algo_defaults
    from ipk_jax.agents.sac.agent import SACAlgo, SACAlgoConfig
    from ipk_jax.agents.sac.equations import SACConfig
    from ipk_jax.loops.sim import PartedEpoch, TrainConfig, Trainer
    from ipk_jax.stops import stop_signals

    env = ToyEnv()
    c = with_algo_defaults(
        "sac",
        env.action_size,
        sac=SACConfig(hidden=(16,), batch_size=8),
        sac_algo=SACAlgoConfig(replay_capacity=64, initial_exploration=8, learning_starts=8),
    )
    trainer = Trainer(
        env,
        SACAlgo(c["sac"], c["sac_algo"], env.obs_size, env.action_size),
        TrainConfig(steps_per_epoch=8, eval_episodes=0),
    )
    whole, parted = PartedEpoch(trainer, most=8), PartedEpoch(trainer, most=2)
    assert (whole.parts, parted.parts) == (1, 4)

    def bits(tree):
        keys = lambda x: jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x  # noqa: E731
        return [np.asarray(keys(leaf)) for leaf in jax.tree.leaves(tree)]

    a = b = jax.device_put(jax.jit(trainer.init)(jax.random.key(0)), jax.devices()[0])
    for _ in range(2):
        a, b = whole(a), parted(b)
        assert all(np.array_equal(x, y, equal_nan=True) and x.dtype == y.dtype for x, y in zip(bits(a), bits(b)))
        a, b = a[0], b[0]
    assert int(b.agent.sac.step) > 0  # the second epoch learned
    run_part, parts = parted._part, []

    def signalled_in_the_second(ts):
        parts.append(ts)
        if len(parts) == 2:
            os.kill(os.getpid(), signal.SIGINT)
        return run_part(ts)

    parted._part = signalled_in_the_second
    with stop_signals(), pytest.raises(KeyboardInterrupt):
        parted(b)
    assert len(parts) == 2
    assert capsys.readouterr().err.startswith("stopping: the epoch under way ends in about ")


def digest(folder: pathlib.Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_nan_stop_does_not_rewrite_the_last_good_checkpoint(tmp_path):
    run = RunDir(tmp_path / "run")
    run_epochs(fake_runner(), run, epochs=2, seed=0, progress=False)
    before = digest(run.path / CHECKPOINTS)
    with pytest.raises(TrainingDiverged, match=r"params.*epoch 3.*checkpoint .*checkpoints/2"):
        run_epochs(fake_runner(nan_at=3), run, epochs=4, seed=0, resume=True, progress=False)
    assert digest(run.path / CHECKPOINTS) == before
    assert ckpt.intact_steps(run.path / CHECKPOINTS) == [1, 2]


def test_resume_past_a_damaged_step_then_nan_leaves_the_intact_step_alone(tmp_path, capsys):
    run = RunDir(tmp_path / "run")
    run_epochs(fake_runner(), run, epochs=2, seed=0, progress=False)
    flip_bit(data_file(run.path / CHECKPOINTS / "2"))
    intact = digest(run.path / CHECKPOINTS / "1")
    with pytest.raises(TrainingDiverged, match=r"epoch 2; stopped, last good state \(epoch 1\)"):
        run_epochs(fake_runner(nan_at=2), run, epochs=3, seed=0, resume=True, progress=False)
    assert "checkpoint step 2" in capsys.readouterr().err
    assert digest(run.path / CHECKPOINTS / "1") == intact
    assert ckpt.intact_steps(run.path / CHECKPOINTS) == [1]


def test_resume_past_a_damaged_step_rewrites_it_from_the_intact_one(tmp_path):
    run = RunDir(tmp_path / "run")
    run_epochs(fake_runner(), run, epochs=2, seed=0, progress=False)
    (run.path / CHECKPOINTS / "2" / "metadata.json").unlink()
    state = run_epochs(fake_runner(), run, epochs=3, seed=0, resume=True, progress=False)
    assert int(state["epoch"]) == 3 and ckpt.intact_steps(run.path / CHECKPOINTS) == [1, 2, 3]
    clean = RunDir(tmp_path / "clean")
    same = run_epochs(fake_runner(), clean, epochs=3, seed=0, progress=False)
    assert np.array_equal(np.asarray(state["w"]), np.asarray(same["w"]))


def test_a_checkpoint_holding_nan_is_not_resumed(tmp_path):
    run = RunDir(tmp_path / "run")
    bad = {"w": jnp.full((8,), jnp.nan), "epoch": jnp.int32(1), "env_steps": jnp.int32(10)}
    ckpt.save(run.path / CHECKPOINTS, 1, bad, {"epoch": 1})  # as an older version's NaN stop saved it
    with pytest.raises(TrainingDiverged, match=r"params.*NaN/Inf in the checkpoint of epoch 1"):
        run_epochs(fake_runner(), run, epochs=3, seed=0, resume=True, progress=False)


def test_ctrl_c_after_resume_does_not_resave_the_restored_step(tmp_path, capsys):
    run = RunDir(tmp_path / "run")
    run_epochs(fake_runner(), run, epochs=2, seed=0, progress=False)
    before = digest(run.path / CHECKPOINTS)
    state = run_epochs(fake_runner(interrupt_at=3), run, epochs=4, seed=0, resume=True, progress=False)
    assert int(state["epoch"]) == 2 and digest(run.path / CHECKPOINTS) == before
    assert "interrupted: saved epoch 2" in capsys.readouterr().out


# ------------------------------------------------------------------ settings checked for meaning


def cli_error(capsys, *argv) -> str:
    from ipk_jax.train import main

    with pytest.raises(SystemExit) as info:
        main(list(argv))
    assert info.value.code == 2
    return capsys.readouterr().err


def test_replay_capacity_below_batch_size_is_refused(capsys):
    err = cli_error(capsys, "sim", "--algo", "sac", "--sac.batch-size", "512", "--sac-algo.replay-capacity", "100")
    assert "sac_algo.replay_capacity=100" in err and "sac.batch_size=512" in err and ">= sac.batch_size" in err
    err = cli_error(capsys, "gym", "--sac-algo.replay-capacity", "10")
    assert "sac_algo.replay_capacity=10" in err


def test_nonnegative_d0_is_refused(capsys):
    for d0 in ("0", "0.5"):
        err = cli_error(capsys, "sim", "--ipk.zeta.d0", d0)
        assert f"ipk.zeta.d0={float(d0)!r} must be < 0" in err


def test_settings_checks_follow_the_algorithm():
    from ipk_jax.agents.ipk.agent import IPKConfig
    from ipk_jax.agents.ipk.equations import ZetaConfig
    from ipk_jax.agents.registry import resolve
    from ipk_jax.agents.sac.agent import SACAlgoConfig
    from ipk_jax.commands import SimCommand

    tiny = SACAlgoConfig(replay_capacity=8)
    resolve(SimCommand(algo="basic", sac_algo=tiny))  # no learner: nothing to refuse
    with pytest.raises(ValueError, match="replay_capacity"):
        resolve(SimCommand(algo="mbpo", sac_algo=tiny))
    resolve(SimCommand(algo="sac", ipk=IPKConfig(zeta=ZetaConfig(d0=1.0))))  # ipk's settings unused
    with pytest.raises(ValueError, match="ipk.zeta.d0"):
        resolve(SimCommand(algo="ipk", ipk=IPKConfig(zeta=ZetaConfig(d0=1.0))))


def test_learning_starts_beyond_the_run_warns():
    from ipk_jax.agents.registry import SettingsWarning, resolve
    from ipk_jax.agents.sac.agent import SACAlgoConfig
    from ipk_jax.commands import SimCommand
    from ipk_jax.loops.sim import TrainConfig
    from ipk_jax.robot.command import RealCommand

    late = SACAlgoConfig(learning_starts=2000)
    with pytest.warns(SettingsWarning, match=r"learning_starts=2000 >= the run's 2000 env steps"):
        resolve(SimCommand(algo="sac", sac_algo=late, train=TrainConfig(epochs=2, steps_per_epoch=1000)))
    with pytest.warns(SettingsWarning, match="900 env steps"):  # the robot: 3 episodes x 300 steps
        resolve(RealCommand(algo="sac", episodes=3, sac_algo=late))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        resolve(SimCommand(algo="sac", sac_algo=late, train=TrainConfig(epochs=3, steps_per_epoch=1000)))


# ------------------------------------------------------------------ one owner per run directory


HOLD_LOCK = """
import sys, time
from ipk_jax.rundir import RunDir
run = RunDir(sys.argv[1]).lock()  # kept: the lock lives as long as the object
print("locked", flush=True)
time.sleep(float(sys.argv[2]))
"""


def hold_in_subprocess(path: pathlib.Path, seconds: float):
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(path), str(seconds)], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_a_second_process_is_refused_naming_the_holder(tmp_path):
    from ipk_jax.rundir import RunDirBusy

    run = tmp_path / "run"
    proc = hold_in_subprocess(run, 30)
    try:
        with pytest.raises(RunDirBusy, match=rf"in use: pid {proc.pid} on "):
            RunDir(run).lock()
    finally:
        proc.kill()
        proc.wait()
    assert (run / ".lock").exists()  # a kill leaves the file (naming a process that is gone) ...
    RunDir(run).lock().unlock()  # ... but the dead holder's lock went with it: taken over
    assert not (run / ".lock").exists()  # and released, the file goes


def test_the_lock_is_held_until_released_or_collected(tmp_path):
    import gc
    import os

    from ipk_jax.rundir import RunDirBusy

    first = RunDir(tmp_path).lock()
    with pytest.raises(RunDirBusy, match=rf"pid {os.getpid()}"):
        RunDir(tmp_path).lock()
    first.unlock()
    second = RunDir(tmp_path).lock()
    del second
    gc.collect()
    assert not (tmp_path / ".lock").exists()  # collected: released, and its file removed
    with RunDir(tmp_path):
        pass


def old_run(path: pathlib.Path) -> pathlib.Path:
    run = RunDir(path)
    run.write_json("config.json", {"algo": "sac"})
    ckpt.save(path / CHECKPOINTS, 4, small_state(4), {"epoch": 4})
    (path / "metrics.csv").write_text("epoch,env_steps\n4,40\n")
    (path / "notes.txt").write_text("mine")
    return path


def test_a_fresh_run_into_a_used_directory_is_refused_or_replaced(tmp_path):
    from ipk_jax.rundir import RunDirNotEmpty, open_run_dir

    path = old_run(tmp_path / "run")
    with pytest.raises(RunDirNotEmpty, match=r"not empty \(checkpoints, config.json.*--resume .*--run.overwrite"):
        open_run_dir(tmp_path, path, None, "sac")
    assert ckpt.all_steps(path / CHECKPOINTS) == [4]  # refused: nothing touched
    run = open_run_dir(tmp_path, path, None, "sac", overwrite=True)
    assert run.locked and run.contents() == ["notes.txt"]  # the old run's files went, others stay
    run.unlock()
    resumed = open_run_dir(tmp_path, None, old_run(tmp_path / "other"), "sac")  # --resume is allowed
    assert resumed.locked and ckpt.all_steps(resumed.path / CHECKPOINTS) == [4]
    from ipk_jax.rundir import RunDirBusy

    with pytest.raises(RunDirBusy):  # and owned, as a fresh run is
        open_run_dir(tmp_path, None, resumed.path, "sac")


def test_the_cli_refuses_a_used_or_busy_run_dir_before_compiling(tmp_path, capsys):
    path = old_run(tmp_path / "used")
    for argv in (["gym", "--run.dir", str(path)], ["sim", "--algo", "basic", "--run.dir", str(path)]):
        err = cli_error(capsys, *argv)
        assert f"--run.dir {path} is not empty" in err and "--run.overwrite" in err
    assert (path / "config.json").read_text() == '{\n  "algo": "sac"\n}\n'  # not rewritten
    busy = tmp_path / "busy"
    holder = RunDir(busy).lock()
    err = cli_error(capsys, "gym", "--run.dir", str(busy))
    assert "is in use: pid" in err and not (busy / "config.json").exists()
    holder.unlock()


@pytest.mark.parametrize(
    "name", ["sac-../../escaped", "..", "sac-ipk_jax/ContinuumTracking-v0", "/abs/path", "a\\..\\b"]
)
def test_run_directory_names_stay_under_the_root(tmp_path, name):
    root = tmp_path / "runs"
    run = RunDir.create(root, name)
    assert run.path.parent == root and run.path.resolve().parent == root.resolve()
    assert "/" not in run.path.name and not run.path.name.startswith(".")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs"]


def test_run_directories_created_in_the_same_second_differ(tmp_path):
    paths = {RunDir.create(tmp_path, "sac-Pendulum-v1").path for _ in range(3)}
    assert len(paths) == 3


# ------------------------------------------------------------------ firmware and detection


class StubWorld:
    """What SimFirmware needs of the simulator, without MJX: set-points reached at once."""

    def __init__(self, travel: float = 1.5, drive_s: float = 0.0):
        from types import SimpleNamespace

        self.env = SimpleNamespace(config=SimpleNamespace(motor_travel=travel))
        self.setpoint = np.zeros(4)
        self.drives = 0
        self.drive_s = drive_s  # wall time of one control step (a return to zero then takes a while)

    def drive(self, targets):
        if self.drive_s:
            time.sleep(self.drive_s)
        self.setpoint = np.asarray(targets, np.float64).copy()
        self.drives += 1

    def to_rest(self):
        pass


@pytest.fixture
def stub_link():
    from ipk_jax.robot.driver import DriverConfig, MotorDriver
    from ipk_jax.robot.firmware_sim import SimFirmware

    world = StubWorld()
    with SimFirmware(world, settle_steps=0) as firmware:
        with MotorDriver(firmware.port, DriverConfig(min_interval_s=0.0)) as driver:
            driver.hello()
            yield world, firmware, driver


def test_firmware_refuses_a_replayed_older_set(stub_link):
    from ipk_jax.robot import protocol
    from ipk_jax.robot.errors import FirmwareError

    world, firmware, driver = stub_link
    driver.set([0.1, 0.0, 0.0, 0.0])
    old = protocol.set_command(driver._seq, [0.1, 0.0, 0.0, 0.0])
    driver.set([0.2, 0.0, 0.0, 0.0])
    drives = world.drives
    with pytest.raises(
        FirmwareError, match=rf"stale seq {old.seq}: not newer than the last executed {driver._seq}"
    ) as err:
        driver.transact(old)  # the line of two commands ago, sent again
    assert err.value.code == "SYNTAX"
    assert world.drives == drives and world.setpoint[0] == pytest.approx(0.2)  # not executed
    assert firmware.stale_refused == 1 and firmware.log[-1] == "stale"
    with pytest.raises(FirmwareError, match="stale"):  # ZERO moves the motors too
        driver.transact(protocol.Command("ZERO", old.seq))
    # a retransmission of the last command is still answered from the cache, not refused
    last = protocol.set_command(driver._seq, [0.2, 0.0, 0.0, 0.0])
    assert driver.transact(last).kind == "ENC" and firmware.log[-1] == "resend"
    # STOP is always obeyed, whatever its number; ENC only reads
    assert driver.transact(protocol.Command("STOP", old.seq)).flags & protocol.FLAG_STOPPED
    assert firmware.stopped
    driver.zero()
    assert driver.set([0.3, 0.0, 0.0, 0.0]).positions[0] == pytest.approx(0.3)


def test_sequence_numbers_wrap_and_hello_starts_over(stub_link):
    from ipk_jax.robot.driver import DriverConfig, MotorDriver
    from ipk_jax.robot.firmware_sim import seq_newer

    assert seq_newer(0, 0xFFFF) and seq_newer(1, 0) and seq_newer(0x7FFF, 0)
    assert not seq_newer(5, 5) and not seq_newer(0xFFFF, 0) and not seq_newer(0x8000, 0)
    world, firmware, driver = stub_link
    driver._seq = 0xFFFC
    with pytest.raises(Exception, match="stale seq 65533"):  # serially 65533 is before the last (2)
        driver.set([0.1, 0.0, 0.0, 0.0])
    assert firmware.stale_refused == 1
    driver.hello()  # seq 65534: a handshake starts the count over
    for x in (0.1, 0.2, 0.3, 0.4):  # seq 65535, 0, 1, 2
        assert driver.set([x, 0.0, 0.0, 0.0]).positions[0] == pytest.approx(x)
    assert firmware.stale_refused == 1
    with MotorDriver(firmware.port, DriverConfig(min_interval_s=0.0)) as again:  # a restarted host
        again._seq = 0x4000  # a count far from the firmware's: its HELLO starts over
        again.hello()
        assert again.set([0.5, 0.0, 0.0, 0.0]).positions[0] == pytest.approx(0.5)
    assert firmware.stale_refused == 1


@pytest.mark.parametrize(
    "dtype,words",
    [
        (np.float32, r"float32 \(scale 0..1 floats by 255"),
        (np.float64, "float64"),
        (np.uint16, "uint16"),
        (bool, "bool"),
    ],
)
def test_detection_refuses_frames_that_are_not_uint8(dtype, words):
    from ipk_jax.robot.detection import DetectorConfig, detect

    frame = np.zeros((48, 64, 3), np.uint8)
    frame[20:30, 30:40] = (0, 0, 255)  # a red square: found as uint8
    assert detect(frame, DetectorConfig(min_area=10, circularity=0.0, fill=0.0)) is not None
    converted = frame.astype(dtype) / (255 if np.issubdtype(dtype, np.floating) else 1)
    converted = converted.astype(dtype)
    with pytest.raises(ValueError, match=rf"uint8 BGR frame.*got dtype {words}"):
        detect(converted, DetectorConfig(min_area=10, circularity=0.0, fill=0.0))


# ------------------------------------------------------------------ the command line: clear errors


def main_exit(capsys, *argv) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of `python -m ipk_jax.train ARGV`, run in-process."""
    from ipk_jax.train import main

    with pytest.raises(SystemExit) as info:
        main([str(a) for a in argv])
    out = capsys.readouterr()
    return info.value.code, out.out, out.err


@pytest.mark.parametrize(
    "env_id,words",
    [
        ("NoSuchEnv-v9", "not a registered gymnasium id"),
        ("CartPole-v1", "action space must be a 1-D Box, got Discrete(2)"),
        ("nomodule:Foo-v0", "cannot be made (ModuleNotFoundError"),
        ("../../Pendulum-v1", "not a registered gymnasium id"),
    ],
)
def test_a_bad_env_id_stops_before_the_run_directory_is_made(tmp_path, capsys, env_id, words):
    code, out, err = main_exit(capsys, "gym", "--env", env_id, "--run.root", tmp_path / "runs")
    assert code == 2 and f"--env {env_id!r}" in err and words in err, err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "runs").exists() and sorted(tmp_path.iterdir()) == []


def gym_run(path: pathlib.Path, epochs_done: int = 2, epochs: int = 5, **changes) -> pathlib.Path:
    """A gym run directory as `train gym` leaves it after `epochs_done` of `epochs` epochs (the
    fake runner's epochs; no env is stepped)."""
    from ipk_jax.agents.registry import resolve
    from ipk_jax.agents.sac.agent import SACAlgoConfig
    from ipk_jax.commands import GymCommand, RunConfig
    from ipk_jax.loops.sim import TrainConfig

    cmd = resolve(
        GymCommand(
            train=TrainConfig(epochs=epochs, steps_per_epoch=10, eval_episodes=0),
            sac_algo=SACAlgoConfig(initial_exploration=5, learning_starts=5),
            run=RunConfig(dir=path, progress=False),
            **changes,
        )
    )
    run = RunDir(path)
    run.write_json("config.json", cmd)
    run_epochs(fake_runner(), run, epochs=epochs_done, seed=0, progress=False)
    return path


def command_run(path: pathlib.Path, name: str) -> pathlib.Path:
    """A run directory holding only the config of command `name` (defaults)."""
    from ipk_jax.train import COMMANDS

    RunDir(path).write_json("config.json", COMMANDS[name]())
    return path


@pytest.mark.parametrize("made_by,resumed_as", [("gym", "sim"), ("sim", "gym"), ("sim", "real"), ("real", "gym")])
def test_resuming_another_commands_run_is_refused_naming_both(tmp_path, capsys, made_by, resumed_as):
    path = command_run(tmp_path / "run", made_by)
    before = digest(path)
    code, _, err = main_exit(capsys, resumed_as, "--resume", path)
    assert code == 2, err
    assert f"that is a `{made_by}` run, not a `{resumed_as}` one" in err
    assert f"python -m ipk_jax.train {made_by} --resume {path}" in err
    assert digest(path) == before and "Traceback" not in err


@pytest.mark.parametrize("state", ["no checkpoints/", "empty checkpoints/", "only a partial step"])
def test_a_run_with_a_config_but_no_checkpoint_says_so(tmp_path, capsys, state):
    path = command_run(tmp_path / "run", "gym")
    if state != "no checkpoints/":
        (path / CHECKPOINTS).mkdir()
    if state == "only a partial step":  # a save cut off before it was committed
        (path / CHECKPOINTS / "1").mkdir()
    before = digest(path)
    code, _, err = main_exit(capsys, "gym", "--resume", path)
    assert code == 2 and "no checkpoint in that run directory" in err, err
    assert digest(path) == before


def test_a_run_whose_every_checkpoint_is_damaged_is_refused_before_anything_runs(tmp_path, capsys):
    path = gym_run(tmp_path / "run")
    for step in (1, 2):
        (path / CHECKPOINTS / str(step) / "metadata.json").unlink()
    code, _, err = main_exit(capsys, "gym", "--resume", path)
    assert code == 2 and "no intact checkpoint" in err and "step 1" in err and "step 2" in err


def test_resume_refuses_flags_it_would_ignore(tmp_path, capsys):
    path = gym_run(tmp_path / "run")
    before = digest(path)
    for argv, words in [
        (["--sac.gamma", "0.9"], "--sac.gamma 0.9 (the run has 0.99)"),
        (["--env", "MountainCarContinuous-v0"], "--env 'MountainCarContinuous-v0' (the run has 'Pendulum-v1')"),
        (["--run.seed", "3", "--sac.hidden", "8", "8"], "--run.seed 3 (the run has 0)"),
        (["--run.dir", tmp_path / "elsewhere"], "--run.dir"),
        (["--run.overwrite"], "--run.overwrite True (the run has False)"),
    ]:
        code, _, err = main_exit(capsys, "gym", "--resume", path, *argv)
        assert code == 2 and words in err, err
        assert "only --train.epochs, --run.progress, --run.wandb may be given" in err
    assert digest(path) == before and not (tmp_path / "elsewhere").exists()


def test_resume_applies_the_safe_flags_and_keeps_the_saved_epoch_count(tmp_path):
    from ipk_jax.commands import GymCommand, RunConfig
    from ipk_jax.runs import resumed_command

    path = gym_run(tmp_path / "run", epochs_done=2, epochs=5)
    plain = GymCommand(resume=path)
    assert resumed_command(plain, ["--resume", str(path)]).train.epochs == 5  # not the default 15
    # given explicitly, even at its default value, the epoch count applies
    assert resumed_command(GymCommand(resume=path), ["--resume", str(path), "--train.epochs", "15"]).train.epochs == 15
    quiet = resumed_command(GymCommand(resume=path, run=RunConfig(progress=False)), ["--run.no-progress"])
    assert quiet.run.progress is False and quiet.train.epochs == 5
    same = resumed_command(GymCommand(resume=path), ["--sac.gamma", "0.99"])  # agrees with the run: fine
    assert same.sac.gamma == 0.99 and same.resume == path


def test_resume_with_nothing_left_to_run_is_refused(tmp_path, capsys):
    path = gym_run(tmp_path / "run", epochs_done=3, epochs=3)
    code, _, err = main_exit(capsys, "gym", "--resume", path)
    assert code == 2 and "has done 3 of its 3 epochs; pass --train.epochs N with N > 3" in err, err
    code, _, err = main_exit(capsys, "gym", "--resume", path, "--train.epochs", "2")
    assert code == 2 and "has done 3 of its 2 epochs" in err


@pytest.mark.parametrize(
    "damage,words",
    [
        ("delete", "metrics.csv is missing"),
        ("empty", "metrics.csv is empty"),
        ("drop the last row", "metrics.csv ends at env step 10"),
    ],
)
def test_a_missing_history_on_resume_is_refused(tmp_path, capsys, damage, words):
    path = gym_run(tmp_path / "run")
    csv = path / "metrics.csv"
    if damage == "delete":
        csv.unlink()
    else:
        lines = csv.read_text().splitlines(keepends=True)
        csv.write_text("" if damage == "empty" else "".join(lines[:-1]))
    before = digest(path)
    code, _, err = main_exit(capsys, "gym", "--resume", path)
    assert code == 2 and words in err and "checkpoint is at env step 20 (after 2 epochs)" in err, err
    assert digest(path) == before


def fake_gym(monkeypatch, **kwargs):
    """`train gym` with the fake epoch runner in place of the host loop (Pendulum is still made)."""
    import ipk_jax.experiment

    monkeypatch.setattr(ipk_jax.experiment, "gym_epoch_runner", lambda cmd, env: fake_runner(**kwargs))


def test_ctrl_c_exits_130_with_the_resume_command_and_the_run_resumes(tmp_path, capsys, monkeypatch):
    from ipk_jax.records import read_csv_rows

    path = tmp_path / "run"
    fake_gym(monkeypatch, interrupt_at=3)
    code, out, err = main_exit(capsys, "gym", "--run.dir", path, *GYM_4_EPOCHS)
    assert code == 130
    assert f"interrupted; continue with: python -m ipk_jax.train gym --resume {path}" in err
    assert "wrote" not in out and "interrupted: saved epoch 2" in out
    assert [r["epoch"] for r in read_csv_rows(path / "metrics.csv")] == [1, 2]
    assert not (path / ".lock").exists()  # the lock released and its file removed
    fake_gym(monkeypatch)
    from ipk_jax.train import main

    main(["gym", "--resume", str(path)])  # the command it printed: goes on to the saved 4 epochs
    assert "wrote" in capsys.readouterr().out
    assert [r["epoch"] for r in read_csv_rows(path / "metrics.csv")] == [1, 2, 3, 4]
    assert ckpt.latest_step(path / CHECKPOINTS) == 4


def test_ctrl_c_before_the_first_checkpoint_says_there_is_nothing_to_resume(tmp_path, capsys, monkeypatch):
    import ipk_jax.experiment

    def compiling(cmd, env):
        raise KeyboardInterrupt

    monkeypatch.setattr(ipk_jax.experiment, "gym_epoch_runner", compiling)
    path = tmp_path / "run"
    code, out, err = main_exit(capsys, "gym", "--run.dir", path, "--run.no-progress")
    assert code == 130 and "interrupted; nothing was written" in err and "nothing to resume" in err
    assert "wrote" not in out and not path.exists()  # no directory holding only its `.lock`


def test_gym_help_says_a_resume_starts_a_fresh_episode(capsys):
    code, out, _ = main_exit(capsys, "gym", "--help")
    assert code == 0 and "episode boundary" in out and "internal state is not saved" in " ".join(out.split())


# ------------------------------------------------------------------ the robot loop recovers


def test_zero_brings_back_a_motor_reported_over_range_while_it_moves():
    """ZERO and its polling are not range-checked: the over-range motor is what they recover."""
    from ipk_jax.robot.driver import DriverConfig, MotorDriver
    from ipk_jax.robot.errors import EncoderOverRange
    from ipk_jax.robot.firmware_sim import SimFirmware

    world = StubWorld(drive_s=0.02)  # settling 10 steps: the return takes ~0.2 s, polled every 0.02 s
    with (
        SimFirmware(world, settle_steps=10) as firmware,
        MotorDriver(firmware.port, DriverConfig(min_interval_s=0.0, poll_interval_s=0.02)) as driver,
    ):
        driver.hello()
        firmware.faults.overrange_after_sets = 1
        firmware.faults.overrange_replies = 5  # the SET's, STOP's and ZERO's replies and two polls
        with pytest.raises(EncoderOverRange):
            driver.set([0.3, 0.0, 0.0, 0.0])
        assert driver.stop().positions[0] == 2.5
        reading = driver.zero()
        assert firmware.faults.overrange_replies == 0  # the polls did see it over range, while moving
        assert not reading.moving and np.max(np.abs(reading.positions)) < 1e-6
        assert firmware.log.count("ENC") >= 2 and firmware.error is None


def test_still_over_range_once_the_return_is_done_is_fatal_at_once():
    from ipk_jax.robot.driver import DriverConfig, MotorDriver
    from ipk_jax.robot.errors import EncoderOverRange
    from ipk_jax.robot.firmware_sim import SimFirmware

    with (
        SimFirmware(StubWorld(), settle_steps=2) as firmware,
        MotorDriver(firmware.port, DriverConfig(min_interval_s=0.0, poll_interval_s=0.02)) as driver,
    ):
        driver.hello()
        driver.set([0.3, 0.0, 0.0, 0.0])
        firmware.faults.overrange_after_sets = 0
        firmware.faults.overrange_replies = 10**6  # a broken encoder
        t0 = time.monotonic()
        with pytest.raises(EncoderOverRange, match="still over range after a return to zero: .*motor 1 at \\+2.5"):
            driver.zero()
        assert time.monotonic() - t0 < 2.0  # not only after zero_timeout_s (15 s)


class StubCamera:
    """A fixed frame with a red disc slightly off centre: the target always in view (no rendering)."""

    def __init__(self):
        import cv2

        self.frame = np.zeros((240, 320, 3), np.uint8)
        cv2.circle(self.frame, (170, 125), 20, (0, 0, 255), -1)
        self.reads = 0

    def read(self, timeout_s: float) -> np.ndarray:
        self.reads += 1
        return self.frame

    def close(self):
        pass


def stub_session(tmp_path, firmware_kwargs=None, episodes=2, task_length=5, setup=None):
    """A basic-controller session through the real loop and the pty firmware, on the stub world
    and camera (small jitted functions only, no MJX). Returns (result or the abort, firmware)."""
    from ipk_jax.commands import PriorConfig, RunConfig
    from ipk_jax.envs import EnvConfig
    from ipk_jax.robot.backends import Backends, StaticRig
    from ipk_jax.robot.command import RealCommand
    from ipk_jax.robot.driver import DriverConfig, MotorDriver
    from ipk_jax.robot.errors import RobotStopped
    from ipk_jax.robot.firmware_sim import SimFirmware
    from ipk_jax.robot.session import run_session

    table = tmp_path / "prior.json"
    table.write_text(json.dumps({"table": [[0.0, 1.0], [-1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]}))
    cmd = RealCommand(
        episodes=episodes,
        env=EnvConfig(task_length=task_length),
        driver=DriverConfig(timeout_s=0.3, min_interval_s=0.0, poll_interval_s=0.02),
        prior=PriorConfig(table=table),
        run=RunConfig(dir=tmp_path / "run", progress=False, keep_checkpoints=3),
    )
    world = StubWorld()
    firmware = SimFirmware(world, settle_steps=2, **(firmware_kwargs or {}))
    firmware.start()
    backends = Backends(StubCamera(), MotorDriver(firmware.port, cmd.driver), StaticRig(), world, firmware)
    if setup is not None:
        setup(backends)
    with backends:
        try:
            return run_session(cmd, backends), firmware
        except RobotStopped as err:
            return err, firmware


def test_an_over_range_episode_ends_and_the_next_begins(tmp_path):
    """The motor still reads over range when STOP and ZERO answer (a real motor takes a while to
    come back): the episode ends as "overrange", the return to zero completes, the run goes on."""

    def setup(b):
        b.firmware.faults.overrange_after_sets = 2
        b.firmware.faults.overrange_replies = 3  # the 2nd SET's reply, the STOP's and the ZERO's

    result, firmware = stub_session(tmp_path, setup=setup)
    assert not isinstance(result, Exception), result
    first, second = result.rows
    assert first["outcome"] == "overrange" and first["task_length"] == 1 and "motor 1" in first["note"]
    assert second["outcome"] != "overrange" and second["task_length"] > 0
    stop = firmware.log.index("STOP")
    assert firmware.log[stop + 1] == "ZERO" and firmware.faults.overrange_replies == 0
    assert ckpt.read_metadata(tmp_path / "run" / CHECKPOINTS)["episodes"] == 2


def test_a_slow_save_between_episodes_does_not_stop_the_run_through_the_watchdog(tmp_path, monkeypatch):
    """The line is idle from the return to zero until the next episode's first SET (the checkpoint
    is saved, the target found); the firmware's watchdog stops the motors meanwhile, and a ZERO
    right before that SET clears it."""
    from ipk_jax.robot.session import RealSink

    save = RealSink.save

    def slow_save(self, state):
        time.sleep(0.6)  # twice the watchdog period
        return save(self, state)

    monkeypatch.setattr(RealSink, "save", slow_save)
    result, firmware = stub_session(tmp_path, {"watchdog_s": 0.3}, episodes=3, task_length=3)
    assert not isinstance(result, Exception), result
    assert [r["episode"] for r in result.rows] == [0, 1, 2]
    assert firmware.watchdog_trips >= 2 and [r["watchdog_cleared"] for r in result.rows][1:] == [1, 1]
    # ZEROs: the session's first, one after each episode, and one per cleared watchdog stop
    cleared = sum(r["watchdog_cleared"] for r in result.rows)
    assert firmware.log.count("ZERO") == 1 + 3 + cleared and firmware.log.count("STOP") == 0


def test_the_watchdog_trips_only_after_its_period_of_silence():
    from ipk_jax.robot import protocol
    from ipk_jax.robot.driver import DriverConfig, MotorDriver
    from ipk_jax.robot.firmware_sim import SimFirmware

    with (
        SimFirmware(StubWorld(), settle_steps=0, watchdog_s=0.3) as firmware,
        MotorDriver(firmware.port, DriverConfig(min_interval_s=0.0)) as driver,
    ):
        driver.hello()
        for _ in range(8):  # a command every 0.1 s keeps it quiet
            time.sleep(0.1)
            assert not driver.set([0.1, 0.0, 0.0, 0.0]).stopped
        assert firmware.watchdog_trips == 0
        time.sleep(0.5)
        reading = driver.read_encoders()
        assert reading.stopped and reading.flags & protocol.FLAG_WATCHDOG and firmware.watchdog_trips == 1
        from ipk_jax.robot.errors import FirmwareError

        with pytest.raises(FirmwareError, match="STOPPED"):
            driver.set([0.2, 0.0, 0.0, 0.0])
        assert not driver.zero().stopped and driver.set([0.2, 0.0, 0.0, 0.0]).positions[0] == pytest.approx(0.2)


# ------------------------------------------------------------------ protocol fuzzing


def test_random_lines_are_refused_whole_and_never_move_the_motors():
    from ipk_jax.robot import protocol
    from ipk_jax.robot.firmware_sim import SimFirmware

    rng = np.random.default_rng(0)
    world = StubWorld()
    firmware = SimFirmware(world)  # not started: lines go straight to its handler
    for _ in range(3000):
        line = bytes(rng.integers(0, 256, int(rng.integers(0, 200))).astype(np.uint8))
        reply = protocol.parse_reply(protocol.decode(firmware._handle(line.replace(b"\n", b""))))
        assert reply.kind == "ERR" and reply.code in ("CRC", "UNKNOWN", "SYNTAX")
    assert world.drives == 0 and firmware.error is None


def random_payload(rng) -> str:
    words = [
        "SET",
        "ENC",
        "ZERO",
        "STOP",
        "HELLO",
        "OK",
        "ERR",
        "-",
        "1e9",
        "nan",
        "inf",
        "-0",
        "1.5",
        "0.1",
        "65535",
        "65536",
        "-1",
        "x",
        "1.4999",
        "3",
    ]
    if rng.random() < 0.3:  # well formed, with set-points up to twice the travel
        return " ".join(["SET", str(int(rng.integers(0, 0x10000))), *(f"{x:.4f}" for x in rng.uniform(-3, 3, 4))])
    fields = [words[i] for i in rng.integers(0, len(words), int(rng.integers(1, 8)))]
    if rng.random() < 0.5:
        fields.insert(1, str(int(rng.integers(0, 70000))))
    return " ".join(fields)


def test_valid_crc_random_payloads_never_break_the_firmware_or_exceed_its_travel():
    from ipk_jax.robot import protocol
    from ipk_jax.robot.firmware_sim import SimFirmware

    rng = np.random.default_rng(1)
    world = StubWorld()
    firmware = SimFirmware(world)
    for _ in range(5000):
        payload = random_payload(rng)
        reply = protocol.parse_reply(protocol.decode(firmware._handle(protocol.encode(payload))))
        assert reply.kind in ("OK", "ENC", "ERR")
        assert np.all(np.abs(world.setpoint) <= 1.5 + 1e-9) and np.all(np.isfinite(world.setpoint))
    assert firmware.error is None and world.drives > 0  # some were valid SETs, and executed


def test_valid_crc_random_replies_are_a_frame_error_or_a_reply_for_the_host():
    from ipk_jax.robot import protocol

    rng = np.random.default_rng(2)
    for _ in range(5000):
        payload = random_payload(rng)
        try:
            reply = protocol.parse_reply(protocol.decode(protocol.encode(payload)))
        except protocol.FrameError:
            continue
        assert reply.kind in ("OK", "ENC", "ERR")
        if reply.kind == "ENC":
            assert len(reply.encoders) == 4 and all(np.isfinite(reply.encoders))


def test_replayed_sets_in_any_order_execute_nothing_old(stub_link):
    from ipk_jax.robot import protocol

    world, firmware, driver = stub_link
    sent = []
    for i in range(1, 21):
        driver.set([0.05 * i, 0.0, 0.0, 0.0])
        sent.append(protocol.set_command(driver._seq, [0.05 * i, 0.0, 0.0, 0.0]))
    drives = world.drives
    rng = np.random.default_rng(3)
    for command in rng.permutation(np.array(sent, dtype=object)):
        reply = protocol.parse_reply(protocol.decode(firmware._handle(command.encode().rstrip(b"\n"))))
        if command == sent[-1]:
            assert reply.kind == "ENC"  # the last one again: its cached reply, not run twice
        else:
            assert reply.kind == "ERR" and "stale seq" in reply.text
    assert world.drives == drives and world.setpoint[0] == pytest.approx(1.0)
    assert firmware.stale_refused == 19


def test_ctrl_c_in_the_first_epoch_resumes_from_the_fresh_state(tmp_path, capsys, monkeypatch):
    from ipk_jax.records import read_csv_rows
    from ipk_jax.train import main

    path = tmp_path / "run"
    fake_gym(monkeypatch, interrupt_at=1)
    code, _, err = main_exit(
        capsys,
        "gym",
        "--run.dir",
        path,
        "--train.epochs",
        "2",
        "--train.steps-per-epoch",
        "10",
        "--run.no-progress",
        "--sac-algo.initial-exploration",
        "5",
        "--sac-algo.learning-starts",
        "5",
    )
    assert code == 130 and f"--resume {path}" in err and ckpt.all_steps(path / CHECKPOINTS) == [0]
    fake_gym(monkeypatch)
    main(["gym", "--resume", str(path)])  # no metrics.csv yet, and none needed: no epoch was logged
    assert [r["epoch"] for r in read_csv_rows(path / "metrics.csv")] == [1, 2]


def real_run(path: pathlib.Path, episodes_done: int = 2, episodes: int = 2, motion: str = "clock") -> pathlib.Path:
    """A real-robot run directory as the loop leaves it (config, prior, checkpoint, episodes.csv), its
    target moving as `motion` says (a clock run may go on on hardware)."""
    from ipk_jax.envs import EnvConfig
    from ipk_jax.robot.command import RealCommand

    run = RunDir(path)
    run.write_json("config.json", RealCommand(episodes=episodes, env=EnvConfig(target_motion=motion)))
    run.write_json("prior.json", {"table": [[0.0, 1.0], [-1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]})
    ckpt.save(path / CHECKPOINTS, episodes_done, small_state(), {"episodes": episodes_done, "env_steps": 30})
    run.write_csv("episodes.csv", [{"episode": i, "env_steps": 15 * (i + 1)} for i in range(episodes_done)])
    return path


def test_real_resume_keeps_the_saved_episode_count_and_refuses_other_flags(tmp_path, capsys):
    from ipk_jax.robot.command import RealCommand
    from ipk_jax.runs import resumed_command

    path = real_run(tmp_path / "run", episodes_done=2, episodes=2)
    code, _, err = main_exit(capsys, "real", "--resume", path)  # not raised to the default 3
    assert code == 2 and "has done 2 of its 2 episodes; pass --episodes N with N > 2" in err, err
    code, _, err = main_exit(capsys, "real", "--resume", path, "--episodes", "4", "--driver.travel", "1.0")
    assert code == 2 and "--driver.travel 1.0 (the run has 1.5)" in err
    assert (
        "only --episodes, --max-env-steps, --camera, --port, --realtime, --learner, --learner-nice, --run.progress, --run.wandb may be given"
        in err
    )
    argv = ["--resume", str(path), "--episodes", "3", "--camera", "0", "--port", "/dev/ttyUSB0"]
    merged = resumed_command(RealCommand(resume=path, episodes=3, camera="0", port="/dev/ttyUSB0"), argv)
    assert (merged.episodes, merged.camera, merged.port, merged.resume) == (3, "0", "/dev/ttyUSB0", path)
    # a run whose target the simulated rig moved on ('advance') cannot go on on hardware
    advance = real_run(tmp_path / "advance", motion="advance")
    code, _, err = main_exit(
        capsys, "real", "--resume", advance, "--episodes", "3", "--camera", "0", "--port", "/dev/null"
    )
    assert code == 2 and "--env.target-motion advance: a hardware target" in err, err
    (path / "episodes.csv").unlink()
    code, _, err = main_exit(capsys, "real", "--resume", path, "--episodes", "3")
    assert code == 2 and "episodes.csv is missing" in err


def test_sigterm_keeps_the_last_epoch_exits_143_with_the_resume_command(tmp_path, capsys, monkeypatch):
    """A scheduler's SIGTERM (SLURM's before a kill or at preemption) is taken as Ctrl-C is: the
    epoch under way is abandoned, the finished ones kept, the resume command printed, status 143."""
    import os
    import signal

    from ipk_jax.records import read_csv_rows

    runner = fake_runner()
    epoch = runner.epoch

    def terminated_at_3(state):
        if int(state["epoch"]) + 1 == 3:
            os.kill(os.getpid(), signal.SIGTERM)
        return epoch(state)

    import ipk_jax.experiment

    monkeypatch.setattr(
        ipk_jax.experiment, "gym_epoch_runner", lambda cmd, env: dataclasses.replace(runner, epoch=terminated_at_3)
    )
    path = tmp_path / "run"
    handler = signal.getsignal(signal.SIGTERM)
    code, out, err = main_exit(
        capsys,
        "gym",
        "--run.dir",
        path,
        "--train.epochs",
        "4",
        "--train.steps-per-epoch",
        "10",
        "--run.no-progress",
        "--sac-algo.initial-exploration",
        "5",
        "--sac-algo.learning-starts",
        "5",
    )
    assert code == 143, err
    assert f"terminated by SIGTERM; continue with: python -m ipk_jax.train gym --resume {path}" in err
    assert [r["epoch"] for r in read_csv_rows(path / "metrics.csv")] == [1, 2]
    assert ckpt.intact_steps(path / CHECKPOINTS) == [1, 2]
    assert not (path / ".lock").exists()
    assert signal.getsignal(signal.SIGTERM) is handler  # the handler before is back
    fake_gym(monkeypatch)
    from ipk_jax.train import main

    main(["gym", "--resume", str(path)])
    assert [r["epoch"] for r in read_csv_rows(path / "metrics.csv")] == [1, 2, 3, 4]


GYM_4_EPOCHS = (
    "--train.epochs",
    "4",
    "--train.steps-per-epoch",
    "10",
    "--run.no-progress",
    "--sac-algo.initial-exploration",
    "5",
    "--sac-algo.learning-starts",
    "5",
)
STOPS = {
    "SIGTERM": (15, 143, "terminated by SIGTERM"),
    "SIGHUP": (1, 129, "terminated by SIGHUP"),
    "SIGINT": (2, 130, "interrupted"),
}


def answered(err: str, stop: str) -> str:
    """stderr after its first line, which must answer the stop signal `stop` at once (what will
    happen, and that a second one stops now)."""
    first, _, rest = err.partition("\n")
    again = "Ctrl-C" if stop == "SIGINT" else stop
    assert first.startswith("stopping: ") and first.endswith(f"; {again} again to stop now"), err
    return rest


def signal_inside(monkeypatch, target, name: str, signum: int, after) -> list:
    """Make `target.name` send `signum` to this process on its first call for which `after(*args)`
    holds, then go on (a coroutine function stays one); returns the list that records the call."""
    import asyncio
    import inspect
    import os

    original, sent = getattr(target, name), []

    def due(args):
        if sent or not after(*args):
            return False
        sent.append(args)
        os.kill(os.getpid(), signum)
        return True

    if inspect.iscoroutinefunction(original):

        async def slowed(*args, **kwargs):
            if due(args):
                await asyncio.sleep(0.3)  # still writing when the main thread takes the signal
            return await original(*args, **kwargs)

    else:

        def slowed(*args, **kwargs):
            due(args)
            return original(*args, **kwargs)

    monkeypatch.setattr(target, name, slowed)
    return sent


@pytest.mark.parametrize(
    "where,stop", [*(("orbax writing the arrays", stop) for stop in STOPS), ("writing the manifest", "SIGTERM")]
)
def test_a_signal_during_a_save_lets_it_finish_and_stops_as_at_an_epoch_boundary(
    tmp_path, capsys, monkeypatch, where, stop
):
    """The signal comes while epoch 3's checkpoint is being written (`tmp-3-PID` exists): in orbax's
    writer thread, the main thread waiting for it, or in this package's own files. The save
    finishes, the run stops with epoch 3 kept, and nothing else is printed."""
    from ipk_jax.records import read_csv_rows

    signum, status, words = STOPS[stop]
    in_the_third = lambda *args: any((tmp_path / "run" / CHECKPOINTS).glob("tmp-3-*"))  # noqa: E731
    if where == "orbax writing the arrays":
        from orbax.checkpoint._src.serialization import type_handlers

        sent = signal_inside(monkeypatch, type_handlers.NumpyHandler, "_open_and_write", signum, in_the_third)
    else:
        is_manifest = lambda path, text: pathlib.Path(path).name == "manifest.json" and in_the_third()  # noqa: E731
        sent = signal_inside(monkeypatch, ckpt, "atomic_write_text", signum, is_manifest)
    fake_gym(monkeypatch)
    path = tmp_path / "run"
    code, out, err = main_exit(capsys, "gym", "--run.dir", path, *GYM_4_EPOCHS)
    assert sent and code == status, err
    again = "Ctrl-C" if stop == "SIGINT" else stop
    assert err == (  # the signal answered at once, then how the run ended, and nothing else
        f"stopping: the epoch just finished is being saved, then the run stops; {again} again to stop now\n"
        f"{words}; continue with: python -m ipk_jax.train gym --resume {path}\n"
    )
    assert f"interrupted: saved epoch 3 at {path / CHECKPOINTS / '3'}" in out
    assert ckpt.intact_steps(path / CHECKPOINTS) == [1, 2, 3]
    assert [r["epoch"] for r in read_csv_rows(path / "metrics.csv")] == [1, 2, 3]
    assert not [p for p in (path / CHECKPOINTS).iterdir() if p.name.startswith("tmp-")]


@pytest.mark.parametrize("stop", ["SIGTERM", "SIGHUP"])
def test_a_signal_before_the_epoch_loop_is_said_and_leaves_no_directory(tmp_path, capsys, monkeypatch, stop):
    import os
    import signal

    import ipk_jax.experiment

    signum, status, words = STOPS[stop]

    def compiling(cmd, env):  # the signal comes while the epoch compiles
        os.kill(os.getpid(), signum)
        return fake_runner()

    monkeypatch.setattr(ipk_jax.experiment, "gym_epoch_runner", compiling)
    # Without a handler of the run's the signal would end pytest itself: this one stands in for that end.
    monkeypatch.setattr(
        signal, "default_handler", signal.signal(signum, lambda *a: pytest.fail("killed")), raising=False
    )
    try:
        code, out, err = main_exit(capsys, "gym", "--run.dir", tmp_path / "run", *GYM_4_EPOCHS)
    finally:
        signal.signal(signum, signal.default_handler)
    rest = answered(err, stop)
    assert code == status and rest.startswith(f"{words}; nothing was written") and rest.count("\n") == 1, err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "stop,cut_anywhere",
    [
        ("SIGINT", False),
        # the handler raises inside the callback, and Python reports the raise it swallows
        pytest.param(
            "SIGINT", True, marks=pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
        ),
        ("SIGTERM", False),
        ("SIGHUP", False),
    ],
)
def test_a_signal_inside_a_gc_callback_is_not_lost(tmp_path, capsys, monkeypatch, stop, cut_anywhere):
    """The signal comes while a garbage-collector callback runs (as JAX's own does), where Python
    swallows any exception: it is recorded, not raised there, and the run stops at its next stop
    point with the last finished epoch kept, the resume line, its status and no lock left. Also
    where the runner may be cut anywhere (the handler raises there, and the raise is lost)."""
    import gc
    import os

    from ipk_jax.records import read_csv_rows

    signum, status, words = STOPS[stop]
    inside = []

    def send(phase, info):
        if phase == "start" and not inside:
            inside.append(phase)
            os.kill(os.getpid(), signum)
            sum(range(1000))  # bytecode to run: the handler runs here, inside the callback

    runner = fake_runner()
    epoch = runner.epoch

    def collecting_at_3(state):
        if int(state["epoch"]) + 1 == 3:
            gc.callbacks.append(send)
            try:
                gc.collect()
            finally:
                gc.callbacks.remove(send)
        return epoch(state)

    import ipk_jax.experiment

    changed = dataclasses.replace(runner, epoch=collecting_at_3, cut_anywhere=cut_anywhere)
    monkeypatch.setattr(ipk_jax.experiment, "gym_epoch_runner", lambda cmd, env: changed)
    path = tmp_path / "run"
    code, out, err = main_exit(capsys, "gym", "--run.dir", path, *GYM_4_EPOCHS)
    assert inside and code == status, err
    assert answered(err, stop) == f"{words}; continue with: python -m ipk_jax.train gym --resume {path}\n"
    assert [r["epoch"] for r in read_csv_rows(path / "metrics.csv")] == [1, 2]
    assert ckpt.intact_steps(path / CHECKPOINTS) == [1, 2]
    assert not (path / ".lock").exists()


SECOND_SIGNAL = """
import dataclasses, os, signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal: a background job's SIGINT is ignored
sys.path.insert(0, {tests!r})
import ipk_jax.experiment
from test_faults import fake_runner

runner = fake_runner()

def stuck_at_3(state):  # a long compiled call: the main thread waits outside Python's reach
    if int(state["epoch"]) + 1 == 3:
        os.kill(os.getpid(), signal.{stop})
        os.kill(os.getpid(), signal.{stop})
        time.sleep(120)
    return runner.epoch(state)

ipk_jax.experiment.gym_epoch_runner = lambda cmd, env: dataclasses.replace(runner, epoch=stuck_at_3, cut_anywhere=False)
from ipk_jax.train import main
main(sys.argv[1:])
"""


@pytest.mark.parametrize("stop", ["SIGINT", pytest.param("SIGTERM", marks=pytest.mark.slow)])  # a process each
def test_a_second_signal_stops_at_once_keeping_the_finished_epochs(tmp_path, stop):
    """Two stop signals while the main thread waits in a call that does not return for minutes: the
    first is answered, the second ends the process at once with the resume line and its status;
    the finished epochs are kept and the lock is gone."""
    import os
    import subprocess
    import sys

    from ipk_jax.records import read_csv_rows

    signum, status, words = STOPS[stop]
    path = tmp_path / "run"
    script = SECOND_SIGNAL.format(tests=str(pathlib.Path(__file__).parent), stop=stop)
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", script, "gym", "--run.dir", str(path), *GYM_4_EPOCHS],
        capture_output=True,
        text=True,
        timeout=100,  # the call it stops in lasts 120 s
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )
    assert proc.returncode == status, proc.stderr[-3000:]
    assert answered(proc.stderr, stop) == f"{words}; continue with: python -m ipk_jax.train gym --resume {path}\n"
    assert [r["epoch"] for r in read_csv_rows(path / "metrics.csv")] == [1, 2]
    assert ckpt.intact_steps(path / CHECKPOINTS) == [1, 2]
    assert not (path / ".lock").exists()
    assert time.perf_counter() - t0 < 100


IMPORT_SIGNAL = """
import importlib.abc, os, runpy, signal, sys
signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal: a background job's SIGINT is ignored

class SignalOnImport(importlib.abc.MetaPathFinder):  # the signal comes as {module} is first imported
    def find_spec(self, name, path, target=None):
        if name == {module!r}:
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.{stop})
        return None

sys.meta_path.insert(0, SignalOnImport())
sys.argv = ["ipk_jax.train", *sys.argv[1:]]
runpy.run_module("ipk_jax.train", run_name="__main__", alter_sys=True)
"""


@pytest.mark.parametrize(  # a process each: one by default
    "stop,module",
    [
        ("SIGTERM", "ipk_jax.runs"),
        pytest.param("SIGHUP", "tyro", marks=pytest.mark.slow),
        pytest.param("SIGINT", "ipk_jax.validate", marks=pytest.mark.slow),
    ],
    ids=["importing", "parsing", "checking"],
)
def test_a_signal_while_the_command_loads_or_is_read_is_one_line(tmp_path, stop, module):
    """`python -m ipk_jax.train` takes the stop signals before its imports: one that comes while
    the trainers are imported, the command line parsed or the command checked ends the command
    with its answer and one line, its status, nothing written."""
    import os
    import subprocess
    import sys

    signum, status, words = STOPS[stop]
    script = IMPORT_SIGNAL.format(module=module, stop=stop)
    proc = subprocess.run(
        [sys.executable, "-c", script, "gym", "--run.root", str(tmp_path / "runs"), *GYM_4_EPOCHS],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )
    assert proc.returncode == status, proc.stderr[-3000:]
    assert answered(proc.stderr, stop) == f"{words}; nothing was written\n"
    assert not (tmp_path / "runs").exists()


def test_a_step_missing_its_commit_marker_is_named_when_an_older_one_is_used(tmp_path, capsys):
    run = RunDir(tmp_path / "run")
    run_epochs(fake_runner(), run, epochs=2, seed=0, progress=False)
    capsys.readouterr()
    (run.path / CHECKPOINTS / "2" / "COMMITTED").unlink()
    state = run_epochs(fake_runner(), run, epochs=3, seed=0, resume=True, progress=False)
    err = capsys.readouterr().err
    assert "checkpoint step 2" in err and "no COMMITTED marker" in err and "skipped" in err, err
    assert int(state["epoch"]) == 3


def test_a_step_missing_its_commit_marker_is_named_once_on_resume(tmp_path, capsys, monkeypatch):
    path = gym_run(tmp_path / "run", epochs_done=3)
    (path / CHECKPOINTS / "3" / "COMMITTED").unlink()
    fake_gym(monkeypatch)
    from ipk_jax.train import main

    main(["gym", "--resume", str(path)])  # the resume's checks look at the steps, then the run restores one
    err = capsys.readouterr().err
    assert err.count("checkpoint step 3") == 1 and "no COMMITTED marker" in err, err


# ------------------------------------------------------------------ input checked before a run directory exists


@pytest.mark.parametrize(
    "argv,words",
    [
        (["gym", "--train.epochs", str(10**30)], f"train.epochs={10**30}: must be in [-2147483648, 2147483647]"),
        (["gym", "--sac-algo.replay-capacity", str(10**12)], "sac_algo.replay_capacity=1000000000000: must be in"),
        (["gym", "--run.seed", "-1"], "run.seed=-1: must be in [0, 4294967295]"),
        (["gym", "--run.seed", str(2**70)], f"run.seed={2**70}: must be in [0, 4294967295]"),
        (["sim", "--env.action-scale", "nan"], "env.action_scale=nan: must be a finite number"),
        (["sim", "--env.reward.final-bonus", "inf"], "env.reward.final_bonus=inf: must be a finite number"),
        (["gym", "--train.epochs", "100000000"], "train.epochs x train.steps_per_epoch = 100,000,000,000 env steps"),
        # refused by the parser, in one line as well (not its box, nor its `__tyro-dummy-inner__` names)
        (["gym", "--train.epochs", "1e30"], "error: train.epochs='1e30': must be an integer"),
        (["gym", "--sac-algo.replay-capacity", "1e12"], "error: sac_algo.replay_capacity='1e12': must be an integer"),
        (["gym", "--sac.gamma", "nan"], "error: SACConfig.gamma must be in (0, 1], got nan"),
        (["gym", "--sac.actor-lr", "inf"], "error: SACConfig.actor_lr must be a finite number > 0, got inf"),
        (["gym", "--train.epochs", "0"], "error: train.epochs must be >= 1, got 0"),
        (["sim", "--env.mode", "nosuch"], "error: env.mode='nosuch': must be one of ['tracking', 'distance']"),
        (["gym", "--nosuch", "3"], "error: unrecognized --nosuch 3; `python -m ipk_jax.train gym --help` lists"),
        (["gym", "--train.epochs"], "error: --train.epochs needs a value"),
    ],
)
def test_input_that_would_fail_a_run_stops_before_the_run_directory_is_made(tmp_path, capsys, argv, words):
    code, _, err = main_exit(capsys, *argv, "--run.root", tmp_path / "runs")
    assert code == 2 and words in err and err.count("\n") == 1 and "Traceback" not in err, err
    assert "tyro" not in err and "\u256d" not in err  # no box
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize(
    "name,text,words",
    [
        ("float.yaml", "train: {epochs: 1.5}\n", "float.yaml: train.epochs=1.5: must be an integer"),
        ("word.yaml", "train:\n  epochs: ten\n", "word.yaml: train.epochs='ten': must be an integer"),
        ("syntax.yaml", "train: {epochs: 3\nrun: [\n", "syntax.yaml: YAML syntax error at line 2, column 4"),
        ("inf.yaml", "sac: {gamma: .inf}\n", "inf.yaml: sac.gamma=inf: must be a finite number"),
        ("algo.yaml", "algo: dqn\n", "algo.yaml: algo='dqn': must be one of ['sac', 'mbpo', 'pilco']"),
        ("config.json", '{"run": {"seed": -1}}', "config.json: run.seed=-1: must be in [0, 4294967295]"),
        (
            "nan.json",
            '{"sac": {"hidden": [64, NaN]}}',
            "nan.json: sac.hidden=[64, nan]: item 1 (nan) must be an integer",
        ),
    ],
)
def test_a_bad_value_in_a_config_file_is_named_before_the_run_directory_is_made(tmp_path, capsys, name, text, words):
    (tmp_path / name).write_text(text)
    code, _, err = main_exit(capsys, "gym", "--config", tmp_path / name, "--run.root", tmp_path / "runs")
    assert code == 2 and words in err and err.count("\n") == 1, err
    assert not (tmp_path / "runs").exists()


def test_a_bad_value_in_a_resumed_runs_config_is_named(tmp_path, capsys):
    path = gym_run(tmp_path / "run")
    config = json.loads((path / "config.json").read_text())
    config["sac"]["gamma"] = "0.9"
    (path / "config.json").write_text(json.dumps(config))
    code, _, err = main_exit(capsys, "gym", "--resume", path)
    assert code == 2 and "config.json of a `gym` run: sac.gamma='0.9': must be a number" in err, err


@pytest.mark.parametrize(
    "settings,words",
    [
        ({"train.epochs": "ten"}, "train.epochs='ten': must be an integer"),
        ({"train.epochs": 1.5}, "train.epochs=1.5: must be an integer"),
        ([("train.epochs", 3)], "settings must be a mapping of dotted names to values"),
        ({"run.seed": 2**70}, "run.seed=1180591620717411303424: must be in [0, 4294967295]"),
        ({"sac.gamma": float("nan")}, "sac.gamma=nan: must be a finite number"),
        ({"sac.hidden": [64, "x"]}, "sac.hidden=[64, 'x']: item 1 ('x') must be an integer"),
    ],
)
def test_the_python_api_refuses_the_same_before_the_run_directory_is_made(tmp_path, monkeypatch, settings, words):
    import re

    import ipk_jax

    monkeypatch.chdir(tmp_path)  # where the default run.root, runs/, would be made
    with pytest.raises(ValueError, match=re.escape(words)):
        ipk_jax.train("gym", settings)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "argv,words",
    [
        (["sim", "--algo", "sac"], "(7-value observations, 4-value actions)"),
        (["gym", "--env", "Pendulum-v1"], "(3-value observations, 1-value actions)"),  # its sizes, once it is made
    ],
)
def test_a_replay_buffer_larger_than_memory_is_refused(tmp_path, capsys, monkeypatch, argv, words):
    from ipk_jax import validate

    monkeypatch.setattr(validate, "memory_limit", lambda: (10**9, "the host's memory"))  # a small host
    rows = 40_000_000  # 1.6 GB at Pendulum's 40 bytes a row
    code, _, err = main_exit(capsys, *argv, "--sac-algo.replay-capacity", rows, "--run.root", tmp_path / "runs")
    assert code == 2 and f"sac_algo.replay_capacity={rows}: the replay buffer would take" in err, err
    assert words in err and "more than the host's memory (1,000,000,000 bytes)" in err
    assert not (tmp_path / "runs").exists()


# ------------------------------------------------------------------ a run's record damaged or missing


def sim_run(path: pathlib.Path, epochs_done: int = 2, epochs: int = 5) -> pathlib.Path:
    """An IPK simulator run directory after `epochs_done` of `epochs` epochs (the fake runner's),
    with the prior.json a calibration writes."""
    from ipk_jax.agents.sac.agent import SACAlgoConfig
    from ipk_jax.commands import RunConfig, SimCommand
    from ipk_jax.loops.sim import TrainConfig

    run = RunDir(path)
    run.write_json(
        "config.json",
        SimCommand(
            train=TrainConfig(epochs=epochs, steps_per_epoch=10, eval_episodes=0),
            sac_algo=SACAlgoConfig(initial_exploration=5, learning_starts=5),
            run=RunConfig(dir=path, progress=False),
        ),
    )
    run.write_json("prior.json", {"table": [[0.0, 1.0], [-1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]], "response": []})
    run_epochs(fake_runner(), run, epochs=epochs_done, seed=0, progress=False)
    return path


PRIOR_DAMAGE = {
    # name: (damage, words naming what is wrong)
    "truncated": (lambda p: truncate(p), " is unreadable (JSONDecodeError"),
    "garbled": (lambda p: p.write_bytes(b"\xff\xfe" + p.read_bytes()[2:]), " is unreadable (UnicodeDecodeError"),
    "keyless": (lambda p: p.write_text('{"tabel": [[0, 1]]}'), ' holds no "table"'),
    "not 4x2": (
        lambda p: p.write_text('{"table": [[0, 1]]}'),
        ": the prior table must be 4x2 finite numbers, got [[0.0, 1.0]]",
    ),
}


@pytest.mark.parametrize("damage", list(PRIOR_DAMAGE))
def test_a_damaged_prior_is_named_on_resume_and_by_load(tmp_path, capsys, damage):
    import ipk_jax

    path = sim_run(tmp_path / "run")
    harm, words = PRIOR_DAMAGE[damage]
    harm(path / "prior.json")
    before = digest(path)
    code, _, err = main_exit(capsys, "sim", "--resume", path)
    assert code == 2 and f"{path / 'prior.json'}{words}" in err and err.count("\n") == 1, err
    assert digest(path) == before  # never recalibrated, nothing rewritten
    with pytest.raises(ValueError, match=f"prior.json{words}".replace("(", r"\(").replace("[", r"\[")):
        ipk_jax.load(path)


def test_a_deleted_prior_stops_a_resumed_run_instead_of_calibrating_another(tmp_path, capsys):
    path = sim_run(tmp_path / "run")
    (path / "prior.json").unlink()
    code, _, err = main_exit(capsys, "sim", "--resume", path)
    assert (
        code == 2
        and f"error: --resume {path}: {path / 'prior.json'} is missing; a resumed run acts on the prior it "
        f"learned with, so it is not calibrated again"
        in err
    ), err
    assert "Traceback" not in err and not (path / "prior.json").exists()


def test_every_checkpoint_damaged_is_one_error_line_with_status_2(tmp_path, capsys, monkeypatch):
    path = gym_run(tmp_path / "run")
    for step in (1, 2):  # the metadata is intact: the damage shows only when the arrays are read
        flip_bit(data_file(path / CHECKPOINTS / str(step)))
    fake_gym(monkeypatch)
    code, _, err = main_exit(capsys, "gym", "--resume", path)
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert code == 2 and "Traceback" not in err and len(errors) == 1, err
    assert errors[0].startswith(f"error: --resume {path}: no intact checkpoint in {path / CHECKPOINTS}; every step")
    assert "; step 1, state/ unreadable" in errors[0]


def rewrite_rows(csv: pathlib.Path, edit) -> None:
    lines = csv.read_text().splitlines(keepends=True)
    csv.write_text("".join(lines[:1] + edit(lines[1:])))


@pytest.mark.parametrize(
    "damage,words",
    [
        ("a word for a number", "metrics.csv row 2: env_steps='twenty' is not a whole number"),
        ("a lost row", "metrics.csv rows 1-2: epoch 1 is followed by 3; the history must hold one row per epoch"),
        ("a row twice", "metrics.csv rows 2-3: epoch 2 twice"),
        ("garbled bytes", "metrics.csv is unreadable (UnicodeDecodeError"),
        ("a short row", "metrics.csv row 1: 3 of the header's 6 cells"),
    ],
)
def test_a_damaged_history_is_refused_on_resume_naming_the_rows(tmp_path, capsys, damage, words):
    path = gym_run(tmp_path / "run", epochs_done=3)
    csv = path / "metrics.csv"
    if damage == "a word for a number":
        rewrite_rows(
            csv, lambda rows: [rows[0], re.sub(r"(^|,)20(\.0)?(,|\r?$)", r"\1twenty\3", rows[1], count=1), *rows[2:]]
        )
    elif damage == "a lost row":
        rewrite_rows(csv, lambda rows: [rows[0], *rows[2:]])
    elif damage == "a row twice":
        rewrite_rows(csv, lambda rows: [*rows[:2], rows[1], *rows[2:]])
    elif damage == "a short row":
        rewrite_rows(csv, lambda rows: [",".join(rows[0].split(",")[:3]) + "\r\n", *rows[1:]])
    else:
        csv.write_bytes(csv.read_bytes()[:40] + b"\xff\xfe" + csv.read_bytes()[42:])
    before = digest(path)
    code, _, err = main_exit(capsys, "gym", "--resume", path)
    assert code == 2 and words in err and err.count("\n") == 1, err
    assert digest(path) == before


def test_a_cut_off_last_row_is_named_on_resume(tmp_path, capsys):
    path = gym_run(tmp_path / "run", epochs_done=3)
    csv = path / "metrics.csv"
    data = csv.read_bytes()
    csv.write_bytes(
        data[: data.rindex(b",") - 1]
    )  # the file ends inside epoch 3's row (the checkpoint's), a cell short
    before = digest(path)
    code, _, err = main_exit(capsys, "gym", "--resume", path)
    assert code == 2 and err.count("\n") == 1, err
    assert "metrics.csv ends at env step 20 (row 3, after it, is cut off: the file ends inside it)" in err
    assert "but the checkpoint is at env step 30 (after 3 epochs)" in err and digest(path) == before


def test_a_last_row_without_its_line_end_gets_advice_that_can_be_followed(tmp_path, capsys, monkeypatch):
    """Every cell there but no line end: whole, or cut inside its last cell, which cannot be told
    apart; the advice says how to go on if it is whole, and doing so resumes the run."""
    path = gym_run(tmp_path / "run", epochs_done=3)
    csv = path / "metrics.csv"
    csv.write_bytes(csv.read_bytes()[:-1])  # only the last newline gone
    code, _, err = main_exit(capsys, "gym", "--resume", path)
    assert code == 2 and err.count("\n") == 1, err
    assert "(row 3, after it, has no line end: it may be cut off)" in err
    assert f"If row 3 is whole, end the file with a line end (echo >> {csv}) and resume; else start a new run" in err
    with open(csv, "a") as f:  # the advice followed
        f.write("\n")
    fake_gym(monkeypatch)
    from ipk_jax.records import read_csv_rows
    from ipk_jax.train import main

    main(["gym", "--resume", str(path), "--train.epochs", "4"])
    assert [r["epoch"] for r in read_csv_rows(csv)] == [1, 2, 3, 4]


@pytest.mark.parametrize("row", ["cut off", "whole"])
def test_a_row_past_the_checkpoint_is_replaced_with_a_note(tmp_path, capsys, monkeypatch, row):
    """Epoch 3's row is there but its checkpoint is not (a kill before the save was committed)."""
    from ipk_jax.records import read_csv_rows

    path = gym_run(tmp_path / "run", epochs_done=3)
    shutil.rmtree(path / CHECKPOINTS / "3")
    csv = path / "metrics.csv"
    if row == "cut off":
        csv.write_bytes(csv.read_bytes()[:-12])
    fake_gym(monkeypatch)
    from ipk_jax.train import main

    main(["gym", "--resume", str(path)])
    err = capsys.readouterr().err
    words = "row 3 is cut off (the file ends inside it); dropped" if row == "cut off" else "row 3 (env_steps past"
    assert f"note: {csv} {words}" in err, err
    rows = read_csv_rows(csv)
    assert [r["epoch"] for r in rows] == [1, 2, 3, 4, 5] and len(set(map(len, rows))) == 1


# ------------------------------------------------------------------ the compile cache


@struct.dataclass
class Outputs:  # a custom pytree node among an exported program's outputs, as a trainer's state is
    w: jax.Array
    parts: tuple
    size: int = struct.field(pytree_node=False, default=3)


def exported_program(directory: pathlib.Path):
    """(lowered, output treedef, whether it was read) of a small program with a struct, a dict,
    a tuple and None among its outputs, exported into `directory`."""
    from ipk_jax import exported

    def fn(x, y):
        return Outputs(w=x * 2.0, parts=(y + 1, None)), {"sum": jnp.sum(x), "y": [y]}

    args = (jax.ShapeDtypeStruct((4,), jnp.float32), jax.ShapeDtypeStruct((), jnp.int32))
    return exported.lowered("test", fn, args, "setup", directory)


def test_an_exported_module_holds_no_pickle_and_a_damaged_one_is_traced_again(tmp_path, monkeypatch):
    """What `ipk_jax.exported` keeps in the cache is data (a JSON header and `jax.export`'s bytes),
    read back without pickle; a flipped byte or a cut-off file is traced again and rewritten (it
    never reaches the compiler), and nothing is read from a directory other users can write."""
    import os
    import pickle

    from ipk_jax import exported

    directory = tmp_path / "exported"
    directory.mkdir(mode=0o700)
    low, tree, read = exported_program(directory)
    (file,) = directory.iterdir()
    assert not read and file.read_bytes().startswith(exported.FORMAT)
    expected = exported.Compiled(low.compile(), tree)(jnp.arange(4.0), jnp.int32(5))

    def refused(*args, **kwargs):
        raise AssertionError("unpickled")

    monkeypatch.setattr(pickle, "loads", refused)
    monkeypatch.setattr(pickle, "load", refused)
    low, tree, read = exported_program(directory)
    assert read and tree == jax.tree.structure(expected)
    got = exported.Compiled(low.compile(), tree)(jnp.arange(4.0), jnp.int32(5))
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.all(a == b)), got, expected))
    for damage in (flip_bit, truncate):
        damage(file)
        low, tree, read = exported_program(directory)
        assert not read and exported.Compiled(low.compile(), tree)(jnp.arange(4.0), jnp.int32(5))[1]["sum"] == 6.0
        assert exported_program(directory)[2]  # traced, and written whole again
    os.chmod(directory, 0o777)
    assert not exported_program(directory)[2]  # a valid file, but anyone could have written it


def test_a_compile_cache_that_is_a_file_or_others_can_write_is_one_line(tmp_path, capsys, monkeypatch):
    import os

    from ipk_jax import compile_cache

    file = tmp_path / "cache"
    file.write_text("")
    monkeypatch.setenv("IPK_JAX_CACHE", str(file))
    monkeypatch.setattr(compile_cache, "DEFAULT_DIR", file)
    code, out, err = main_exit(capsys, "gym", "--run.dir", tmp_path / "run", *GYM_4_EPOCHS)
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"error: IPK_JAX_CACHE={file}: not a directory"), err
    assert not (tmp_path / "run").exists()
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)
    monkeypatch.setenv("IPK_JAX_CACHE", str(shared))
    with pytest.raises(ValueError, match=r"IPK_JAX_CACHE=.*shared: every user may write it \(mode 777\)"):
        compile_cache.checked_dir(shared)
    os.chmod(shared, 0o755)
    assert compile_cache.checked_dir(shared) == shared
    made = compile_cache.checked_dir(tmp_path / "new" / "xla")
    assert os.stat(made).st_mode & 0o077 == 0  # a folder it makes: only this user may write it


# ------------------------------------------------------------------ a full disk


def no_space_on(target):
    """A stand-in for `atomic_write_text` that finds the disk full for files under `target`."""
    import errno

    write = ckpt.atomic_write_text

    def full(path, text):
        if target(pathlib.Path(path)):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return write(path, text)

    return full


@pytest.mark.parametrize("where", ["our file", "orbax's arrays"])
def test_a_full_disk_during_a_save_is_one_line_and_leaves_the_last_step_intact(tmp_path, monkeypatch, where):
    from ipk_jax.records import DiskFull

    two_steps(tmp_path)
    before = digest(tmp_path)
    if where == "our file":
        monkeypatch.setattr(ckpt, "atomic_write_text", no_space_on(lambda p: p.name == "manifest.json"))
    else:  # orbax (TensorStore) words it in its own exception
        import orbax.checkpoint as ocp

        def full(self, *args, **kwargs):
            raise ValueError("RESOURCE_EXHAUSTED: Error writing local file: No space left on device [OS error: 28]")

        monkeypatch.setattr(ocp.Checkpointer, "save", full)
    with pytest.raises(DiskFull) as info:
        ckpt.save(tmp_path, 3, small_state(3), {"epoch": 3})
    message = str(info.value)
    assert f"no space left on the device of {tmp_path}: what it writes needs about " in message
    assert " bytes, " in message and "bytes are free" in message and "\n" not in message
    needed = int(message.split("needs about ")[1].split(" bytes")[0].replace(",", ""))
    assert needed == sum(p.stat().st_size for p in (tmp_path / "2").rglob("*") if p.is_file())  # a step on disk
    assert digest(tmp_path) == before and ckpt.intact_steps(tmp_path) == [1, 2]  # no tmp-3-*, step 2 as it was


def test_writes_still_in_flight_after_a_full_disk_leave_no_temporary_folder(tmp_path, monkeypatch):
    """TensorStore's writes still under way when a save fails bring files back into `tmp-<step>-<pid>`
    after it was removed: it is removed again once they are done."""
    from ipk_jax.records import DiskFull

    remove, late = shutil.rmtree, []

    def a_write_lands_after(path, *args, **kwargs):
        remove(path, *args, **kwargs)
        if not late and pathlib.Path(path).name.startswith("tmp-"):
            late.append(path)
            (pathlib.Path(path) / "state" / "d").mkdir(parents=True)
            (pathlib.Path(path) / "state" / "d" / "chunk").write_bytes(b"late")

    monkeypatch.setattr(ckpt.shutil, "rmtree", a_write_lands_after)
    monkeypatch.setattr(ckpt, "atomic_write_text", no_space_on(lambda p: p.name == "manifest.json"))
    with pytest.raises(DiskFull):
        ckpt.save(tmp_path, 3, small_state(3), {"epoch": 3})
    assert late and sorted(p.name for p in tmp_path.iterdir()) == []


def test_the_free_space_is_said_where_the_folder_is_not_made_yet(tmp_path):
    from ipk_jax.records import disk_full

    message = str(disk_full(tmp_path / "run" / "checkpoints", 10**30))
    assert "needs about" in message and "bytes are free" in message and "unknown" not in message
    message = str(disk_full(tmp_path, 10))  # less than is free: more was being written when it failed
    assert "needs about 10 bytes, more with the writes under way then; " in message, message


def test_a_full_disk_stops_a_run_with_one_line_and_the_run_resumes(tmp_path, capsys, monkeypatch):
    from ipk_jax.records import read_csv_rows

    path = tmp_path / "run"
    fake_gym(monkeypatch)
    monkeypatch.setattr(ckpt, "atomic_write_text", no_space_on(lambda p: p.parent.name.startswith("tmp-3-")))
    code, _, err = main_exit(
        capsys,
        "gym",
        "--run.dir",
        path,
        "--train.epochs",
        "4",
        "--train.steps-per-epoch",
        "10",
        "--run.no-progress",
        "--sac-algo.initial-exploration",
        "5",
        "--sac-algo.learning-starts",
        "5",
    )
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert f"error: no space left on the device of {path / CHECKPOINTS}: what it writes needs about " in err
    assert f"continue with: python -m ipk_jax.train gym --resume {path}" in err
    assert ckpt.intact_steps(path / CHECKPOINTS) == [1, 2]
    assert not [p for p in (path / CHECKPOINTS).iterdir() if p.name.startswith("tmp-")]
    assert not (path / ".lock").exists()  # the lock released and its file removed
    monkeypatch.undo()  # space freed
    fake_gym(monkeypatch)
    from ipk_jax.train import main

    main(["gym", "--resume", str(path)])
    assert [r["epoch"] for r in read_csv_rows(path / "metrics.csv")] == [1, 2, 3, 4]


def test_a_full_disk_when_a_file_or_the_lock_is_written_is_one_line(tmp_path, capsys, monkeypatch):
    import errno
    import os

    from ipk_jax.records import DiskFull, atomic_write_text

    target = tmp_path / "metrics.csv"
    target.write_text("epoch\n1\n")

    def full(fd, *args):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)  # where a full disk shows when writes are buffered
    with pytest.raises(DiskFull, match=rf"device of {tmp_path}: what it writes needs about 10 bytes"):
        atomic_write_text(target, "epoch\n1\n2\n")
    monkeypatch.undo()
    assert target.read_text() == "epoch\n1\n" and sorted(p.name for p in tmp_path.iterdir()) == ["metrics.csv"]
    monkeypatch.setattr(os, "pwrite", full)  # the lock file names its holder
    code, _, err = main_exit(capsys, "gym", "--run.dir", tmp_path / "run")
    assert code == 2 and f"error: no space left on the device of {tmp_path / 'run'}" in err and err.count("\n") == 1, (
        err
    )
    assert not (tmp_path / "run").exists()  # no directory holding a 0-byte `.lock`
    (tmp_path / "mine").mkdir()  # one the user made: kept, empty
    code, _, err = main_exit(capsys, "gym", "--run.dir", tmp_path / "mine")
    assert code == 2 and list((tmp_path / "mine").iterdir()) == []


# ------------------------------------------------------------------ interrupted saves and leftovers


def test_ctrl_c_during_a_save_keeps_the_epoch_that_had_finished(tmp_path, capsys, monkeypatch):
    from ipk_jax.records import read_csv_rows

    write = ckpt.atomic_write_text
    pressed = []

    def ctrl_c_in_the_third_save(path, text):
        if pathlib.Path(path).parent.name.startswith("tmp-3-") and not pressed:
            pressed.append(path)
            raise KeyboardInterrupt  # after orbax wrote the arrays, before the manifest
        return write(path, text)

    monkeypatch.setattr(ckpt, "atomic_write_text", ctrl_c_in_the_third_save)
    run = RunDir(tmp_path / "run")
    state = run_epochs(fake_runner(), run, epochs=5, seed=0, progress=False)
    assert pressed and int(state["epoch"]) == 3
    assert "interrupted: saved epoch 3" in capsys.readouterr().out
    assert ckpt.intact_steps(run.path / CHECKPOINTS) == [1, 2, 3]
    assert [r["epoch"] for r in read_csv_rows(run.path / "metrics.csv")] == [1, 2, 3]
    assert not [p for p in (run.path / CHECKPOINTS).iterdir() if p.name.startswith("tmp-")]


def test_what_a_kill_left_half_written_is_removed_when_the_run_is_next_opened(tmp_path, capsys, monkeypatch):
    from ipk_jax.records import read_csv_rows

    path = gym_run(tmp_path / "run", epochs_done=3, epochs=4)
    (path / ".metrics.csv.tmp-99999").write_text("epoch,env_steps\n1,")  # killed while logging
    (path / CHECKPOINTS / "tmp-4-99999" / "state").mkdir(parents=True)  # killed while saving
    (path / CHECKPOINTS / "tmp-4-99999" / "state" / "x").write_bytes(b"0" * 64)
    (path / CHECKPOINTS / "1" / "COMMITTED").unlink()  # killed while pruning step 1
    newer = path / CHECKPOINTS / "9"  # not a kill's doing: left for restore to name
    newer.mkdir()
    fake_gym(monkeypatch)
    from ipk_jax.train import main

    main(["gym", "--resume", str(path)])
    err = capsys.readouterr().err
    assert "removed what an interrupted run left half-written" in err and ".metrics.csv.tmp-99999" in err, err
    assert "checkpoints/1" in err and "checkpoints/tmp-4-99999" in err and "checkpoint step 9" in err
    assert sorted(p.name for p in (path / CHECKPOINTS).iterdir()) == ["2", "3", "4", "9"]
    assert not list(path.glob(".*.tmp-*"))
    assert [r["epoch"] for r in read_csv_rows(path / "metrics.csv")] == [1, 2, 3, 4]


def test_a_directory_without_a_checkpoint_gets_the_same_advice_either_way(tmp_path, capsys):
    path = command_run(tmp_path / "run", "gym")
    (path / CHECKPOINTS).mkdir()
    _, _, resumed = main_exit(capsys, "gym", "--resume", path)
    _, _, fresh = main_exit(capsys, "gym", "--run.dir", path)
    for err in (resumed, fresh):
        assert "nothing to resume" in err and "--run.overwrite" in err, err
    assert "continue that run with --resume" not in fresh


# ------------------------------------------------------------------ an exact gym resume


def test_a_gym_run_resumed_at_an_episode_boundary_equals_one_run_bit_for_bit(tmp_path):
    """Pendulum with 20-step episodes, one per epoch, learning from epoch 2 on: 2 epochs and a
    resume for 2 more log the same rows (wall-clock columns aside) and end in the same state as
    4 epochs in one go, the env's episodes seeded from the run's key either way."""
    import gymnasium

    from ipk_jax.agents.sac.agent import SACAlgoConfig
    from ipk_jax.agents.sac.equations import SACConfig
    from ipk_jax.commands import GymCommand
    from ipk_jax.experiment import gym_epoch_runner
    from ipk_jax.loops.sim import TrainConfig
    from ipk_jax.records import read_csv_rows

    cmd = GymCommand(
        sac=SACConfig(hidden=(8, 8), batch_size=8),
        train=TrainConfig(steps_per_epoch=20, eval_episodes=0),
        sac_algo=SACAlgoConfig(initial_exploration=10, learning_starts=30, replay_capacity=100),
    )

    def epochs(run: RunDir, n: int, resume: bool = False):
        env = gymnasium.make("Pendulum-v1", max_episode_steps=20)
        run_epochs(gym_epoch_runner(cmd, env), run, epochs=n, seed=3, resume=resume, progress=False)
        env.close()

    whole, split = RunDir(tmp_path / "whole"), RunDir(tmp_path / "split")
    epochs(whole, 4)
    epochs(split, 2)
    epochs(split, 4, resume=True)
    clock = ("steps_per_s", "epoch_seconds")
    rows = [
        [{k: v for k, v in r.items() if k not in clock} for r in read_csv_rows(run.path / "metrics.csv")]
        for run in (whole, split)
    ]
    assert [r["episodes"] for r in rows[0]] == [1.0] * 4 and rows[0][3]["update_steps"] > 0
    assert json.dumps(rows[0]) == json.dumps(rows[1])  # as text: NaN (no update yet) equals NaN
    leaves = [
        [
            (e["path"], e["sha256"])
            for e in json.loads((run.path / CHECKPOINTS / "4" / "manifest.json").read_text())["leaves"]
        ]
        for run in (whole, split)
    ]
    assert leaves[0] == leaves[1]
