"""The real-robot path on the simulator (docs/method.md §7): detection on rendered frames, the serial
protocol and driver against the simulated firmware over a pseudo-terminal, the safety rules under
injected faults, calibration through the loop, and short sim-backed real runs.

Compiled programs: only the session's `env.jit_step` / `jit_reset` (shared with tests/test_env.py
through the persistent cache) plus small helpers; SAC's act/observe in a tiny configuration.

Detection tolerance (stated, checked below): over random robot poses with the target in view
(|w|, |l| < 30), every detection agrees with the JAX projection within |Δw|, |Δl| ≤ 0.1 (1 px)
and |Δh| ≤ 1.5 (0.015 model units of distance, 0.6% at the reference distance 2.6), mean |Δh| ≤ 0.5
(the soft area of `detection.soft_area`; a thresholded mask's was biased by the background).
"""

from __future__ import annotations

import dataclasses
import gc
import json
import math
import time

import cv2
import jax
import numpy as np
import pytest

from ipk_jax import checkpoint
from ipk_jax.commands import PriorConfig, RunConfig
from ipk_jax.envs import EnvConfig
from ipk_jax.exits import INTERRUPTED as EXIT_INTERRUPTED
from ipk_jax.exits import ROBOT_FAULT as EXIT_FAULT
from ipk_jax.loops.host import calibration_fns
from ipk_jax.priors import calibrate
from ipk_jax.records import read_csv_rows
from ipk_jax.robot import protocol
from ipk_jax.robot.backends import open_backends
from ipk_jax.robot.camera import FaultInjectingCamera, OpenCVCamera, SimCamera
from ipk_jax.robot.command import RealCommand
from ipk_jax.robot.detection import DetectorConfig, blobs, calibrate_size, detect
from ipk_jax.robot.driver import DriverConfig, MotorDriver
from ipk_jax.robot.errors import (
    CorruptReply,
    EncoderOverRange,
    FirmwareError,
    FrameTimeout,
    RobotStopped,
    SerialTimeout,
)
from ipk_jax.robot.firmware_sim import FirmwareFaults, SimFirmware, corrupt_byte
from ipk_jax.robot.session import run_session
from ipk_jax.robot.sim_world import SimWorld
from ipk_jax.rundir import CHECKPOINTS
from ipk_jax.runs import run_real

TABLE = [[0.0, 1.0], [-1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]  # the simulator's calibrated prior
FAST_DRIVER = DriverConfig(timeout_s=0.3, min_interval_s=0.0)


@pytest.fixture(scope="module")
def world(env):
    return SimWorld(env, seed=3)


@pytest.fixture(scope="module")
def camera(world):
    cam = SimCamera(world)
    yield cam
    cam.close()


@pytest.fixture
def firmware(world):
    world.to_rest()
    world.new_route()
    with SimFirmware(world) as fw:
        yield fw


@pytest.fixture
def driver(firmware):
    with MotorDriver(firmware.port, FAST_DRIVER) as d:
        yield d


# ---------------------------------------------------------------------------------- detection
def random_poses(world, count, seed=0):
    """Random robot shapes (random set-points driven with the env step) with the target at a
    random waypoint; yields (truth, frame) for poses whose target is in view."""
    rng = np.random.default_rng(seed)
    found = 0
    while found < count:
        world.new_route()
        world.to_rest()
        goal = rng.uniform(-1.0, 1.0, 4)
        for _ in range(int(rng.integers(3, 12))):
            world.drive(goal)
        for _ in range(3):
            world.move_target(int(rng.integers(0, 40)))
            truth = world.truth()
            if truth["visible"] and abs(truth["w"]) < 30 and abs(truth["l"]) < 30:
                found += 1
                yield truth


def test_detection_agrees_with_the_projection_over_random_poses(world, camera):
    errors = []
    for truth in random_poses(world, 24):
        found = detect(camera.read(1.0))
        assert found is not None, f"target in view at w={truth['w']:.1f}, l={truth['l']:.1f} not detected"
        errors.append((found.w - truth["w"], found.l - truth["l"], 100 * (found.distance - truth["distance"])))
    e = np.abs(np.asarray(errors))
    print(
        f"\ndetection error over {len(e)} poses: mean |dw| {e[:, 0].mean():.3f} max {e[:, 0].max():.3f}; "
        f"mean |dl| {e[:, 1].mean():.3f} max {e[:, 1].max():.3f}; mean |dh| {e[:, 2].mean():.2f} max {e[:, 2].max():.2f}"
    )
    assert e[:, 0].max() <= 0.1 and e[:, 1].max() <= 0.1
    assert e[:, 2].max() <= 1.5 and e[:, 2].mean() <= 0.5


def test_size_calibration_and_h_at_rest(world, camera):
    world.new_route()
    world.to_rest()
    frame = camera.read(1.0)
    truth = world.truth()
    config = calibrate_size(frame, truth["distance"], DetectorConfig(calib_radius_px=10.0))
    assert config.calib_radius_px == pytest.approx(DetectorConfig().calib_radius_px, abs=0.05)
    found = detect(frame, config)
    assert abs(found.w) < 0.05 and abs(found.l) < 0.05 and abs(found.h) < 0.1
    # The reference distance of h can be given per call (the loop: each episode's start).
    assert detect(frame, config, reference_distance=truth["distance"] - 0.1).h == pytest.approx(10.0, abs=0.1)


def test_no_target_means_none(world, camera):
    world.new_route()
    world.to_rest()
    assert detect(camera.read(1.0)) is not None
    tip = world.env.robot.rest_camera_pos
    world.place_target(tip + np.array([0.0, 0.0, 0.5]))  # behind the camera
    assert not world.truth()["visible"]
    assert detect(camera.read(1.0)) is None
    world.place_target(tip + np.array([2.0, 0.0, -1.0]))  # in front, far outside the image
    assert world.truth()["visible"] and abs(world.truth()["w"]) > 48
    assert detect(camera.read(1.0)) is None
    assert detect(np.full((720, 960, 3), 128, np.uint8)) is None
    world.new_route()


def test_two_blobs_give_the_valid_one(world, camera):
    world.new_route()
    world.to_rest()
    frame = camera.read(1.0)
    target = detect(frame)
    assert target is not None and abs(target.w) < 0.1

    red = (0, 0, 255)
    decoys = frame.copy()
    cv2.rectangle(decoys, (60, 60), (260, 130), red, thickness=-1)  # larger, 3:1 rectangle
    cv2.rectangle(decoys, (700, 500), (780, 580), red, thickness=-1)  # a square (circularity 0.79)
    cv2.line(decoys, (100, 600), (300, 650), red, thickness=9)  # a thick line
    cv2.circle(decoys, (800, 120), 2, red, thickness=-1)  # a speck below min_area
    cv2.circle(decoys, (150, 400), 12, red, thickness=-1)  # a smaller disc: valid, but not the largest
    found = detect(decoys)
    assert found is not None
    assert found.w == pytest.approx(target.w, abs=0.02) and found.l == pytest.approx(target.l, abs=0.02)
    assert len(blobs(decoys, DetectorConfig())) == 5  # the speck does not survive the opening
    valid = [b for b in blobs(decoys, DetectorConfig()) if b.valid(DetectorConfig())]
    assert len(valid) == 2  # the target and the smaller disc

    # Only decoys: the irregular ones are never taken for the target.
    only = np.full_like(frame, 128)
    cv2.rectangle(only, (60, 60), (260, 130), red, thickness=-1)
    cv2.rectangle(only, (700, 500), (780, 580), red, thickness=-1)
    cv2.line(only, (100, 600), (300, 650), red, thickness=9)
    assert detect(only) is None


def test_opencv_camera_reads_a_video_file_then_times_out(tmp_path, world, camera):
    world.new_route()
    world.to_rest()
    frame = camera.read(1.0)
    path = str(tmp_path / "tip.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 5, (960, 720))
    for _ in range(3):
        writer.write(frame)
    writer.release()
    with OpenCVCamera(path) as cam:
        for _ in range(3):
            got = cam.read(2.0)
            assert got.shape == (720, 960, 3)
            found = detect(got)  # through JPEG compression
            assert found is not None and abs(found.w) < 0.3 and abs(found.l) < 0.3
        with pytest.raises(FrameTimeout):
            cam.read(0.3)


def test_opencv_camera_that_cannot_open_is_an_error():
    from ipk_jax.robot.errors import CameraError

    with pytest.raises(CameraError):
        OpenCVCamera("/nonexistent/video.avi")


# ---------------------------------------------------------------------------------- protocol
def test_protocol_round_trip():
    assert protocol.crc8(b"123456789") == 0xF4  # CRC-8/SMBUS check value
    cmd = protocol.set_command(7, [0.1, -1.5, 0.00004, 1.23456])
    line = cmd.encode()
    assert line.startswith(b"SET 7 0.1000 -1.5000 0.0000 1.2346*") and line.endswith(b"\n")
    back = protocol.parse_command(protocol.decode(line))
    assert back.name == "SET" and back.seq == 7 and back.setpoints == (0.1, -1.5, 0.0, 1.2346)
    for name in ("HELLO", "ENC", "ZERO", "STOP"):
        assert protocol.parse_command(protocol.decode(protocol.Command(name, 65535).encode())) == protocol.Command(
            name, 65535
        )
    reply = protocol.enc_reply(9, [0.5, -0.25, 0.0, 1.5], protocol.FLAG_MOVING | protocol.FLAG_LIMIT)
    got = protocol.parse_reply(protocol.decode(reply.encode()))
    assert got.kind == "ENC" and got.seq == 9 and got.encoders == (0.5, -0.25, 0.0, 1.5) and got.flags == 5
    err = protocol.parse_reply(protocol.decode(protocol.err_reply(3, "RANGE", "beyond  travel").encode()))
    assert (err.kind, err.seq, err.code, err.text) == ("ERR", 3, "RANGE", "beyond travel")
    hello = protocol.parse_reply(protocol.decode(protocol.hello_reply(1, 1.5).encode()))
    assert hello.info == ("IPKFW", protocol.VERSION, "4", "1.5000")
    with pytest.raises(ValueError):
        protocol.set_command(1, [0.0, 0.0, float("nan"), 0.0])


def test_every_single_byte_corruption_of_a_reply_is_rejected():
    rng = np.random.default_rng(0)
    lines = [protocol.enc_reply(s, rng.uniform(-1.5, 1.5, 4), s % 16).encode() for s in range(20)]
    lines.append(protocol.hello_reply(4, 1.5).encode())
    rejected = 0
    for line in lines:
        for i in range(len(line) - 1):
            for _ in range(8):
                bad = bytearray(line)
                bad[i] = (bad[i] + int(rng.integers(1, 256))) % 256
                if bad[i] in (0x0A, 0x0D):
                    continue
                with pytest.raises(protocol.FrameError):
                    protocol.parse_reply(protocol.decode(bytes(bad)))
                rejected += 1
    assert rejected > 5000
    for line in lines[:3]:  # the firmware's fault injector too
        with pytest.raises(protocol.FrameError):
            protocol.decode(corrupt_byte(line, rng))
    for junk in (b"", b"*", b"ENC 1 0 0 0 0 0", b"ENC 1 0 0 0 0*00", b"\xff\xfe*12", b"OK*" + b"0" * 200):
        with pytest.raises(protocol.FrameError):
            protocol.decode(junk)


# ------------------------------------------------------------------------ driver <-> firmware
def test_driver_and_firmware_over_a_pty(firmware, driver, world):
    assert firmware.port.startswith("/dev/")
    info = driver.hello()
    assert (info.motors, info.travel) == (4, 1.5)
    steps = world.physics_steps
    reading = driver.set([0.1, -0.1, 0.05, 0.0])
    np.testing.assert_allclose(reading.positions, [0.1, -0.1, 0.05, 0.0], atol=1e-4)
    assert world.physics_steps == steps + 1 and not reading.moving  # lock-step: one control step
    np.testing.assert_allclose(driver.read_encoders().positions, reading.positions)
    assert world.physics_steps == steps + 1  # reading the encoders moves nothing

    # Travel limit: a far set-point is clipped by the driver and reached at the motors' speed.
    reading = driver.set([5.0, 0.0, 0.0, -9.0])
    assert reading.moving
    deadline = time.monotonic() + 5
    while reading.moving and time.monotonic() < deadline:
        reading = driver.read_encoders()
    np.testing.assert_allclose(reading.positions, [1.5, 0.0, 0.0, -1.5], atol=1e-4)
    assert reading.flags & protocol.FLAG_LIMIT
    # The firmware refuses set-points beyond its travel on its own.
    with pytest.raises(FirmwareError) as err:
        driver.transact(protocol.set_command(999, [2.0, 0.0, 0.0, 0.0]))
    assert err.value.code == "RANGE"

    # STOP is latched until ZERO; ZERO returns to 0 (polling while MOVING).
    assert driver.stop().stopped
    with pytest.raises(FirmwareError) as err:
        driver.set([0.0, 0.0, 0.0, 0.0])
    assert err.value.code == "STOPPED"
    zeros = firmware.zeros_completed
    reading = driver.zero()
    assert not reading.stopped and not reading.moving
    np.testing.assert_allclose(reading.positions, 0.0, atol=1e-6)
    assert firmware.zeros_completed == zeros + 1
    # A corrupt command is answered ERR CRC and the driver resends it.
    assert protocol.decode(firmware._handle(b"ENC 5*00")).startswith("ERR - CRC")
    assert firmware.error is None


def test_rate_limit(firmware):
    with MotorDriver(firmware.port, DriverConfig(min_interval_s=0.05)) as d:
        t0 = time.monotonic()  # before the first command: six commands hold at least five intervals
        for _ in range(6):
            d.read_encoders()
        assert time.monotonic() - t0 >= 5 * 0.05
        assert d.stats.commands == 6


def test_corrupt_and_dropped_replies_are_retried_then_fail(firmware, driver, world):
    driver.hello()
    steps = world.physics_steps
    firmware.faults.corrupt_replies = 1
    reading = driver.set([0.1, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(reading.positions, [0.1, 0, 0, 0], atol=1e-4)
    assert driver.stats.corrupt_replies == 1 and driver.stats.retries == 1
    assert world.physics_steps == steps + 1  # the resent SET was not executed twice
    assert firmware.log[-2:] == ["SET", "resend"]

    firmware.faults.drop_replies = 1
    driver.read_encoders()
    assert driver.stats.timeouts == 1 and driver.stats.retries == 2

    firmware.faults.corrupt_replies = 2  # more than driver.retries = 1
    with pytest.raises(CorruptReply):
        driver.read_encoders()
    firmware.faults.drop_replies = 2
    with pytest.raises(SerialTimeout):
        driver.read_encoders()
    firmware.faults = FirmwareFaults()
    np.testing.assert_allclose(driver.read_encoders().positions, [0.1, 0, 0, 0], atol=1e-4)


def test_encoder_over_range_raises_but_stop_gets_through(firmware, driver):
    driver.hello()
    firmware.faults.overrange_after_sets = 2  # the reply to the 2nd SET and the next one
    firmware.faults.overrange_replies = 2
    driver.set([0.1, 0.0, 0.0, 0.0])
    with pytest.raises(EncoderOverRange) as err:
        driver.set([0.2, 0.0, 0.0, 0.0])
    assert "motor 1" in str(err.value) and err.value.positions[0] == 2.5
    assert driver.stop().positions[0] == 2.5  # reported, not raised
    assert np.max(np.abs(driver.zero().positions)) < 1e-6


def test_watchdog_stops_the_motors(world):
    world.to_rest()
    with SimFirmware(world, watchdog_s=0.2) as fw, MotorDriver(fw.port, FAST_DRIVER) as d:
        d.set([0.1, 0, 0, 0])
        time.sleep(0.5)
        reading = d.read_encoders()
        assert reading.stopped and reading.flags & protocol.FLAG_WATCHDOG
        with pytest.raises(FirmwareError):
            d.set([0.2, 0, 0, 0])
        assert not d.zero().stopped


# -------------------------------------------------------------------------------- host loop
@pytest.fixture(scope="module")
def table_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("prior") / "prior.json"
    path.write_text(json.dumps({"table": TABLE}))
    return path


def real_cmd(tmp_path, table_file=None, episodes=2, task_length=10, name="run", **overrides):

    return RealCommand(
        episodes=episodes,
        env=EnvConfig(task_length=task_length),
        driver=FAST_DRIVER,
        prior=PriorConfig(table=table_file),
        run=RunConfig(dir=tmp_path / name, seed=1, keep_checkpoints=3),
        **overrides,
    )


def zero_positions(log):
    return [i for i, name in enumerate(log) if name == "ZERO"]


def test_basic_real_run_returns_to_zero_between_episodes_and_resumes(tmp_path, env, table_file):
    cmd = real_cmd(tmp_path, table_file, episodes=2)
    seen = {}
    run = run_real(cmd, sim_env=env, setup=lambda b: seen.update(b=b))
    fw, world = seen["b"].firmware, seen["b"].world
    rows = read_csv_rows(run / "episodes.csv")
    assert [r["episode"] for r in rows] == [0, 1]
    assert all(1 <= r["task_length"] <= 10 for r in rows)
    assert all(r["outcome"] in ("truncated", "lost", "finished") for r in rows)
    # A return to zero before the first episode, after every episode: SETs of two episodes apart.
    zeros = zero_positions(fw.log)
    sets = [i for i, name in enumerate(fw.log) if name == "SET"]
    assert len(zeros) >= 3 and zeros[0] < sets[0] and zeros[-1] > sets[-1]
    assert any(sets[0] < z < sets[-1] for z in zeros)
    assert fw.zeros_completed >= 3 and np.max(np.abs(world.setpoint)) < 1e-6
    assert checkpoint.latest_step(run / CHECKPOINTS) == 2
    assert json.loads((run / "prior.json").read_text())["table"] == TABLE
    assert json.loads((run / "config.json").read_text())["camera"] == "sim"

    resumed = run_real(dataclasses.replace(RealCommand(), resume=run, episodes=3), sim_env=env)
    assert resumed == run
    rows = read_csv_rows(run / "episodes.csv")
    assert [r["episode"] for r in rows] == [0, 1, 2]
    assert rows[2]["env_steps"] == rows[1]["env_steps"] + rows[2]["task_length"]
    assert checkpoint.read_metadata(run / CHECKPOINTS)["episodes"] == 3

    # Mode II from the saved run (the paper's order): its learned state, env steps and prior.
    mode2 = dataclasses.replace(
        real_cmd(tmp_path, None, episodes=1, name="mode2"), init_from=run, env=EnvConfig(mode="distance", task_length=5)
    )
    run2 = run_real(mode2, sim_env=env)
    rows2 = read_csv_rows(run2 / "episodes.csv")
    assert [r["episode"] for r in rows2] == [0] and rows2[0]["env_steps"] == rows[2]["env_steps"] + rows2[0][
        "task_length"
    ]
    assert json.loads((run2 / "prior.json").read_text())["table"] == TABLE


def sim_run_config(path, **changes):
    """A simulator run directory as `train sim` leaves it, for --init-from (its config only)."""
    from ipk_jax.commands import SimCommand
    from ipk_jax.records import to_jsonable

    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps(to_jsonable(dataclasses.replace(SimCommand(), **changes))))
    return path


def test_init_from_a_simulator_run_with_other_settings_is_refused_before_anything_is_written(tmp_path, capsys):
    from ipk_jax.agents.sac.equations import SACConfig

    sim = sim_run_config(tmp_path / "sim", algo="sac", sac=SACConfig(hidden=(32, 32)))
    for cmd, message in (
        (real_cmd(tmp_path, algo="ipk", init_from=sim), "a run of --algo sac, this one is --algo ipk"),
        (real_cmd(tmp_path, algo="sac", init_from=sim), "sac.hidden ([32, 32] there, [256, 256] here)"),
    ):
        with pytest.raises(SystemExit) as stop:
            run_real(cmd)
        err = capsys.readouterr().err
        assert stop.value.code == 2 and message in err, err
    assert not (tmp_path / "run").exists()


def test_init_from_counts_the_source_runs_env_steps_towards_learning_starts(tmp_path):
    import warnings

    from ipk_jax.agents.registry import SettingsWarning, resolve
    from ipk_jax.agents.sac.agent import SACAlgoConfig
    from ipk_jax.loops.sim import TrainConfig
    from ipk_jax.robot.session import init_source

    late = SACAlgoConfig(learning_starts=2000)  # past this run's 1 x 10 steps, not past 10,000 + 10
    sim = sim_run_config(tmp_path / "sim", algo="sac", sac_algo=late)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SettingsWarning)
        init_source(resolve(real_cmd(tmp_path, algo="sac", episodes=1, init_from=sim, sac_algo=late)))
    short = sim_run_config(
        tmp_path / "short", algo="sac", sac_algo=late, train=TrainConfig(epochs=1, steps_per_epoch=500)
    )
    with pytest.warns(SettingsWarning, match="the run's 510 env steps"):  # 500 there + 10 here
        init_source(resolve(real_cmd(tmp_path, algo="sac", episodes=1, init_from=short, sac_algo=late)))


@pytest.mark.slow  # a simulator training run, then a robot run on the simulated rig
def test_a_real_run_starts_from_a_simulator_runs_learned_state(tmp_path, env, table_file):
    from test_cli import TINY_SAC

    from ipk_jax.agents.sac.agent import SACAlgoConfig
    from ipk_jax.agents.sac.equations import SACConfig
    from ipk_jax.train import main

    main(
        [
            "sim",
            "--algo",
            "sac",
            *TINY_SAC,
            "--train.epochs",
            "1",
            "--run.dir",
            str(tmp_path / "sim"),
            "--run.no-progress",
        ]
    )
    sim_steps = checkpoint.read_metadata(tmp_path / "sim" / CHECKPOINTS)["env_steps"]
    cmd = real_cmd(
        tmp_path,
        table_file,
        episodes=2,
        max_env_steps=1,  # this run's own steps: the simulator's are not counted (it stops after one episode)
        task_length=8,
        algo="sac",
        init_from=tmp_path / "sim",
        sac=SACConfig(hidden=(32, 32), batch_size=16),
        sac_algo=SACAlgoConfig(replay_capacity=256, initial_exploration=8, learning_starts=8, updates_per_step=2),
    )
    run = run_real(cmd, sim_env=env)
    rows = read_csv_rows(run / "episodes.csv")
    assert len(rows) == 1 and sim_steps > 1
    assert rows[0]["env_steps"] == sim_steps + rows[0]["task_length"]  # the simulator's steps carried on
    assert rows[0]["update_steps"] > 0  # past learning_starts from the first step: the buffer came too


def test_sac_real_run(tmp_path, env, table_file):
    from ipk_jax.agents.sac.agent import SACAlgoConfig
    from ipk_jax.agents.sac.equations import SACConfig

    cmd = real_cmd(
        tmp_path,
        table_file,
        episodes=2,
        task_length=8,
        algo="sac",
        sac=SACConfig(hidden=(16, 16), batch_size=4),
        sac_algo=SACAlgoConfig(replay_capacity=64, initial_exploration=4, learning_starts=4, updates_per_step=1),
    )
    run = run_real(cmd, sim_env=env)
    rows = read_csv_rows(run / "episodes.csv")
    assert len(rows) == 2 and rows[-1]["update_steps"] > 0
    assert math.isfinite(rows[-1]["critic_loss"])
    meta = checkpoint.read_metadata(run / CHECKPOINTS)
    assert meta["env_steps"] == sum(r["task_length"] for r in rows)


def test_calibration_through_the_loop_writes_the_simulators_table(tmp_path, env):
    cmd = real_cmd(tmp_path, None, calibrate_only=True)
    with open_backends(cmd, sim_env=env) as b:
        result = run_session(cmd, b)
    expected = calibrate(*calibration_fns(env, jax.random.key(0))).table
    np.testing.assert_array_equal(result.calibration.table, expected)
    saved = json.loads((result.run_dir / "prior.json").read_text())
    np.testing.assert_array_equal(saved["table"], expected)
    assert np.asarray(saved["response"]).shape == (4, 2)
    assert not (result.run_dir / CHECKPOINTS).exists()


class FaultAtSet:
    """A camera whose first read once the firmware has served `at` SETs (a step's frame: a step
    may read two, its own and, after a centring, the next waypoint's) fails by `fault`: 'drop'
    (a lost frame), 'hide' (the target painted out), 'interrupt' (Ctrl-C there) or a signal
    number sent to this process."""

    def __init__(self, camera, firmware, at, fault):
        self.camera, self.firmware, self.at, self.fault, self.fired = camera, firmware, at, fault, False

    def read(self, timeout_s):
        import os

        if self.fired or self.firmware.sets < self.at:
            return self.camera.read(timeout_s)
        self.fired = True
        if self.fault == "drop":
            raise FrameTimeout("injected: frame lost")
        if self.fault == "interrupt":
            raise KeyboardInterrupt
        if self.fault == "hide":
            return FaultInjectingCamera(self.camera, hide={0}).read(timeout_s)
        os.kill(os.getpid(), self.fault)
        return self.camera.read(timeout_s)

    def __getattr__(self, name):
        return getattr(self.camera, name)


def test_target_lost_ends_the_episode_and_returns_to_zero(tmp_path, env, table_file):
    cmd = real_cmd(tmp_path, table_file, episodes=2, task_length=10)
    with open_backends(cmd, sim_env=env) as b:
        b.camera = FaultAtSet(b.camera, b.firmware, 3, "hide")  # the 3rd step's frame
        result = run_session(cmd, b)
        log = b.firmware.log
    first, second = result.rows
    assert first["outcome"] == "lost" and first["task_length"] == 3
    assert first["last_reward"] == pytest.approx(-10.0)  # no image motion seen, and the -10 of a lost target
    assert second["task_length"] > 0
    sets = [i for i, name in enumerate(log) if name == "SET"]
    assert any(sets[2] < z < sets[3] for z in zero_positions(log))  # right after the 3rd SET


def test_encoder_over_range_stops_returns_to_zero_and_goes_on(tmp_path, env, table_file):
    cmd = real_cmd(tmp_path, table_file, episodes=2, task_length=10)
    with open_backends(cmd, sim_env=env) as b:
        b.firmware.faults.overrange_after_sets = 2
        result = run_session(cmd, b)
        log = b.firmware.log
    first, second = result.rows
    assert first["outcome"] == "overrange" and "motor 1" in first["note"]
    assert first["task_length"] == 1  # the 2nd SET's reply was over range: not stored
    stop = log.index("STOP")
    assert log[stop + 1] == "ZERO" and second["outcome"] != "overrange"


def test_persistent_over_range_is_fatal(tmp_path, env, table_file):
    cmd = real_cmd(tmp_path, table_file, episodes=2, task_length=10)
    with open_backends(cmd, sim_env=env) as b:
        b.firmware.faults.overrange_after_sets = 2
        b.firmware.faults.overrange_replies = 10**6
        with pytest.raises(RobotStopped) as err:
            run_session(cmd, b)
    assert "EncoderOverRange" in str(err.value) and checkpoint.latest_step(cmd.run.dir / CHECKPOINTS) == 1
    rows = read_csv_rows(cmd.run.dir / "episodes.csv")
    assert rows[-1]["outcome"] == "overrange"  # the episode ended; its return to zero failed


STOPS = ("ctrl_c", "sigterm")  # stops asked for: the motors also return to zero, exit 130 / 143


@pytest.mark.parametrize("fault", ["dropped_frame", "corrupt_serial", "serial_timeout", *STOPS])
def test_fatal_faults_stop_the_motors_save_and_exit(tmp_path, env, table_file, fault, capsys):
    import signal

    cmd = real_cmd(tmp_path, table_file, episodes=3, task_length=6)

    def setup(b):
        if fault == "dropped_frame":  # episode 1's 2nd step (SETs 1-6 are episode 0's)
            b.camera = FaultAtSet(b.camera, b.firmware, 8, "drop")
        elif fault == "ctrl_c":
            b.camera = FaultAtSet(b.camera, b.firmware, 8, "interrupt")
        elif fault == "sigterm":
            b.camera = FaultAtSet(b.camera, b.firmware, 8, signal.SIGTERM)
        elif fault == "corrupt_serial":
            b.firmware.faults.corrupt_after_sets = 8
        else:
            b.firmware.faults.drop_after_sets = 8
        seen["b"] = b

    seen = {}
    with pytest.raises(SystemExit) as exit_:
        run_real(cmd, sim_env=env, setup=setup)
    codes = {"ctrl_c": EXIT_INTERRUPTED, "sigterm": 128 + signal.SIGTERM}
    assert exit_.value.code == codes.get(fault, EXIT_FAULT)
    message = capsys.readouterr().err
    expected = {
        "dropped_frame": "FrameTimeout",
        "corrupt_serial": "CorruptReply",
        "serial_timeout": "SerialTimeout",
        "ctrl_c": "interrupted (Ctrl-C): motors stopped (STOP acknowledged), returned to zero",
        "sigterm": "terminated by SIGTERM: motors stopped (STOP acknowledged), returned to zero",
    }[fault]
    resume = f"continue with: python -m ipk_jax.train real --resume {cmd.run.dir}"
    assert expected in message and resume in message, message
    fw = seen["b"].firmware
    if fault in STOPS:  # the STOP, then a return to zero
        assert "STOP" in fw.log and "ZERO" in fw.log[fw.log.index("STOP") :] and not fw.stopped
        assert np.max(np.abs(seen["b"].world.setpoint)) < 1e-6
    else:
        assert fw.log[-1] in ("STOP", "resend") and fw.stopped  # the STOP reached the firmware
    if fault in ("corrupt_serial", "serial_timeout"):
        assert "STOP not acknowledged" in message
    else:
        assert "motors stopped" in message
    # The state is saved with the aborted episode counted, and the run resumes from there.
    meta = checkpoint.read_metadata(cmd.run.dir / CHECKPOINTS)
    rows = read_csv_rows(cmd.run.dir / "episodes.csv")
    assert meta["episodes"] == 2 and meta["outcome"] == "aborted"
    assert [r["outcome"] for r in rows][-1] == "aborted" and rows[-1]["env_steps"] == meta["env_steps"]
    if fault == "dropped_frame":
        run_real(dataclasses.replace(RealCommand(), resume=cmd.run.dir, episodes=3), sim_env=env)
        rows = read_csv_rows(cmd.run.dir / "episodes.csv")
        assert [r["episode"] for r in rows] == [0, 1, 2] and rows[2]["outcome"] != "aborted"


def test_config_validation():
    with pytest.raises(ValueError, match="go together"):
        RealCommand(camera="0", port="sim")
    with pytest.raises(ValueError, match="unknown"):
        RealCommand(algo="nope")
    with pytest.raises(ValueError, match="hue_ranges"):
        DetectorConfig(hue_ranges=(0, 10, 170))
    with pytest.raises(ValueError, match="driver.timeout_s"):
        DriverConfig(timeout_s=0)
    with pytest.raises(ValueError, match="--learner-nice 20: must be between 0 and 19"):
        RealCommand(learner_nice=20)
    # a hardware target moves on its own clock: the host cannot move it on
    with pytest.raises(ValueError, match="--env.target-motion advance: a hardware target"):
        RealCommand(camera="0", port="/dev/ttyUSB0")


# ------------------------------------------------------------------ real time, actor/learner split
def tiny_sac(**overrides):
    """test_sac_real_run's learner: its compiled act/observe are reused."""
    from ipk_jax.agents.sac.agent import SACAlgoConfig
    from ipk_jax.agents.sac.equations import SACConfig

    return dict(
        algo="sac",
        sac=SACConfig(hidden=(16, 16), batch_size=4),
        sac_algo=SACAlgoConfig(replay_capacity=64, initial_exploration=4, learning_starts=4, updates_per_step=1),
        **overrides,
    )


def test_lock_step_stays_the_default_and_real_time_learns_in_a_thread():
    assert RealCommand().lock_step and not RealCommand(algo="sac").learner_thread
    assert not RealCommand(realtime=True).learner_thread  # the basic controller learns nothing
    assert RealCommand(algo="ipk", realtime=True).learner_thread
    hardware = {"camera": "0", "port": "/dev/ttyUSB0", "env": EnvConfig(target_motion="clock")}
    assert RealCommand(algo="ipk", **hardware).learner_thread  # hardware is real time
    assert not RealCommand(algo="ipk", realtime=True, learner="inline").learner_thread
    with pytest.raises(ValueError, match="simulated robot"):
        RealCommand(realtime=True, **hardware)


def test_pacer_keeps_the_period_from_set_to_set():
    from ipk_jax.robot.runner import Pacer

    pacer = Pacer(0.05)
    pacer.start()
    reads, sets = [], []
    for step in range(12):
        pacer.before_set()
        sets.append(time.monotonic())
        pacer.before_read()
        reads.append(time.monotonic())
        time.sleep(0.03 if step == 8 else 0.01)  # the frame, detection and acting; one slow step
    gaps = np.diff(sets)
    assert np.all(gaps >= 0.05 - 1e-4) and np.median(gaps) < 0.056
    assert len(pacer.intervals) == 11 and pacer.intervals == pytest.approx(list(gaps), abs=2e-3)
    # the frame is read as late as the work allows, never earlier than half a period after a SET
    assert all(0.025 - 1e-3 <= r - s <= 0.05 for s, r in zip(sets[1:], reads[1:]))
    assert pacer.lead == pytest.approx(0.03 + 0.005, abs=0.01)  # the slow step's work leads now


def test_realtime_firmware_keeps_the_world_going(world):
    world.to_rest()
    world.new_route()
    period = 0.1
    with SimFirmware(world, period_s=period, settle_steps=1) as fw, MotorDriver(fw.port, FAST_DRIVER) as d:
        d.hello()
        d.zero()
        steps = world.physics_steps
        time.sleep(0.5)
        assert world.physics_steps == steps  # at rest after a return to zero: the world waits
        d.set([0.05, 0.0, 0.0, 0.0])
        time.sleep(0.02)
        assert world.physics_steps == steps + 1  # a SET's control step runs on arrival
        time.sleep(1.0)  # a host that stalls: the world goes on, one step per period, motors held
        stalled = world.physics_steps - steps - 1
        assert 8 <= stalled <= 11 and fw.held_steps == stalled
        np.testing.assert_allclose(world.setpoint, [0.05, 0, 0, 0], atol=1e-6)
        # a host faster than the period: the world never runs more than half a period ahead
        t0, before = time.monotonic(), world.physics_steps
        for i in range(10):
            d.set([0.05 + 0.01 * i, 0.0, 0.0, 0.0])
            time.sleep(0.02)
        elapsed = time.monotonic() - t0
        # one step per period, plus the first SET's step and the up to half a period the world may
        # already lag at t0 (it takes a held step only once it lags that much)
        assert world.physics_steps - before <= elapsed / period + 2.0
        assert fw.error is None


def test_learner_thread_learns_every_transition_once_in_order_and_its_parameters_reach_the_actor(tmp_path, table_file):
    from ipk_jax.agents.registry import make_algo
    from ipk_jax.envs.continuum import ACTION_SIZE, OBS_SIZE
    from ipk_jax.loops.host import JittedAlgo
    from ipk_jax.robot.learner import Learner

    cmd = real_cmd(tmp_path, table_file, **tiny_sac())
    algo = make_algo(cmd, OBS_SIZE, ACTION_SIZE, TABLE)
    jitted = JittedAlgo(algo)
    agent0 = algo.init(jax.random.key(0))
    learner = Learner(jitted.observe, agent0, 0)
    key, env_steps, rng = jax.random.key(1), 0, np.random.default_rng(0)
    versions, handed = [], []
    for i in range(24):
        agent, version = learner.latest()
        versions.append(version)
        obs = rng.normal(size=OBS_SIZE).astype(np.float32)
        key, env_steps, transition, learn_key, *_ = jitted.act_step(
            agent, key, env_steps, obs, lambda a, i=i: (obs + 0.1, float(i), i % 7 == 6)
        )
        learner.put(transition, learn_key, env_steps)
        handed.append((transition, learn_key, env_steps))
        if i % 8 == 7:
            learner.wait(60.0)  # the actor goes on with what the learner has published
            agent, version = learner.latest()
            assert agent is learner.agent and version == i + 1
    learner.wait(60.0)
    learner.close()
    final = learner.agent
    # every transition reached the replay buffer exactly once, in the order taken
    assert int(final.buffer.size) == 24
    np.testing.assert_array_equal(np.asarray(final.buffer.data.reward[:24]), np.arange(24, dtype=np.float32))
    # the learner's parameters reached the actor: later steps acted with later states
    assert versions[0] == 0 and versions[8] == 8 and versions[16] == 16 and versions == sorted(versions)
    assert int(final.sac.step) == 24 - 4 + 1  # G = 1 from learning_starts on
    # the learner is the lock-step sequence of `observe` calls on the same transitions and keys
    inline = agent0
    for transition, learn_key, steps in handed:
        inline, _ = jitted.observe(inline, transition, learn_key, steps)
    for a, b in zip(jax.tree.leaves(inline), jax.tree.leaves(final)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


class CollectorWatchingCamera:
    """A camera that notes, at every frame read, whether Python's garbage collector is on and the
    nice of the learner thread."""

    def __init__(self, camera):
        self.camera, self.collector_on, self.learner_nice = camera, [], []

    def read(self, timeout_s):
        import os
        import threading

        self.collector_on.append(gc.isenabled())
        for thread in threading.enumerate():
            if thread.name == "learner" and thread.native_id is not None:
                self.learner_nice.append(os.getpriority(os.PRIO_PROCESS, thread.native_id))
        return self.camera.read(timeout_s)

    def __getattr__(self, name):
        return getattr(self.camera, name)


def test_sac_real_run_with_a_learner_thread_stores_every_step(tmp_path, env, table_file):
    import os

    cmd = real_cmd(
        tmp_path, table_file, episodes=5, task_length=8, learner="thread", learner_nice=3, max_env_steps=9, **tiny_sac()
    )
    with open_backends(cmd, sim_env=env) as b:
        b.camera = watched = CollectorWatchingCamera(b.camera)
        result = run_session(cmd, b)
    # no collection in an episode (it would stop the actor): each is collected after its return to zero
    assert len(watched.collector_on) >= 9 and not any(watched.collector_on) and gc.isenabled()
    # --learner-nice reaches the learner thread, relative to the actor's (by the last read, once it has set its own)
    assert watched.learner_nice and watched.learner_nice[-1] == min(19, os.getpriority(os.PRIO_PROCESS, 0) + 3)
    rows, state = read_csv_rows(result.run_dir / "episodes.csv"), result.state
    steps = sum(r["task_length"] for r in rows)
    assert rows[-1]["env_steps"] >= 9 > rows[-2]["env_steps"]  # the episode that reached max_env_steps was the last
    assert checkpoint.read_metadata(result.run_dir / CHECKPOINTS)["env_steps"] == steps
    assert int(state.env_steps) == steps and int(state.agent.buffer.size) == steps
    rewards = np.asarray(state.agent.buffer.data.reward[:steps])
    assert rewards.sum() == pytest.approx(sum(r["episode_return"] for r in rows), abs=1e-3)
    assert rows[-1]["update_steps"] > 0 and 0 < rows[-1]["updates_per_step"] <= 1.0
    assert all(r["learner_wait_s"] >= 0 and r["period_max_s"] >= r["period_p50_s"] > 0 for r in rows)
    assert all(r["gc_s"] > 0 for r in rows)


def test_short_realtime_run_keeps_the_period_while_a_learner_thread_learns(tmp_path, env, table_file):
    from ipk_jax.robot.command import SimBackendConfig

    cmd = real_cmd(
        tmp_path,
        table_file,
        episodes=2,
        task_length=8,
        realtime=True,
        sim=SimBackendConfig(settle_steps=2),
        **tiny_sac(),
    )
    assert cmd.learner_thread
    seen = {}
    run = run_real(cmd, sim_env=env, setup=lambda b: seen.update(b=b))
    rows = read_csv_rows(run / "episodes.csv")
    assert [r["episode"] for r in rows] == [0, 1]
    for r in rows:
        # SET to SET, never shorter; longer only where the frame, detection and acting overran (a loaded CPU)
        assert 0.2 - 1e-3 <= r["period_p50_s"] <= 0.5, r
        assert r["period_max_s"] < 1.0 and r["learner_backlog_max"] >= 1
    assert rows[-1]["update_steps"] > 0 and rows[-1]["updates_per_step"] > 0
    fw = seen["b"].firmware
    assert fw.period_s == pytest.approx(0.2) and fw.error is None
    assert checkpoint.read_metadata(run / CHECKPOINTS)["env_steps"] == sum(r["task_length"] for r in rows)


def test_ctrl_c_with_a_learner_thread_saves_every_step_learned_and_resumes(tmp_path, env, table_file, capsys):
    cmd = real_cmd(tmp_path, table_file, episodes=3, task_length=6, learner="thread", **tiny_sac())
    with pytest.raises(SystemExit) as exit_:
        run_real(
            cmd, sim_env=env, setup=lambda b: setattr(b, "camera", FaultAtSet(b.camera, b.firmware, 8, "interrupt"))
        )
    assert exit_.value.code == EXIT_INTERRUPTED and "--resume" in capsys.readouterr().err
    # the motors stopped, the learner finished what it was handed, and the checkpoint holds all of it
    meta = checkpoint.read_metadata(cmd.run.dir / CHECKPOINTS)
    rows = read_csv_rows(cmd.run.dir / "episodes.csv")
    assert meta["outcome"] == "aborted" and rows[-1]["env_steps"] == meta["env_steps"] == 6 + 1
    run_real(dataclasses.replace(RealCommand(), resume=cmd.run.dir, episodes=3), sim_env=env)
    rows = read_csv_rows(cmd.run.dir / "episodes.csv")
    assert [r["episode"] for r in rows] == [0, 1, 2] and rows[2]["env_steps"] == 7 + rows[2]["task_length"]


def test_the_learner_lowers_xlas_pool_to_its_own_nice_while_it_runs():
    import os

    from ipk_jax.robot import learner as learner_mod

    jax.block_until_ready(jax.numpy.zeros(1) + 1)  # JAX's backend (and XLA's pool) up
    pool = learner_mod.xla_pool_threads()
    assert pool, "XLA:CPU's intra-op pool threads not found by name"
    before = {tid: os.getpriority(os.PRIO_PROCESS, tid) for tid in pool}
    learner = learner_mod.Learner(lambda agent, *_: (agent, {}), jax.numpy.zeros(1), 0, nice_below=10)
    learner.put(None, None, 1)
    learner.wait(10.0)
    # 10 below this (the actor's) thread, however niced the test run is
    assert learner.nice == min(19, os.getpriority(os.PRIO_PROCESS, 0) + 10)
    assert os.getpriority(os.PRIO_PROCESS, learner.native_id) == learner.nice
    assert all(os.getpriority(os.PRIO_PROCESS, tid) >= learner.nice for tid in pool)
    learner.close()
    if os.geteuid() == 0:  # raising a priority again needs the privilege
        assert {tid: os.getpriority(os.PRIO_PROCESS, tid) for tid in pool} == before


def test_robot_dispatch_is_set_only_before_jax_starts():
    from ipk_jax import compile_cache

    jax.block_until_ready(jax.numpy.zeros(1) + 1)
    compile_cache.configure_xla_flags(robot=True)  # too late here: the setting keeps saying what the client does
    assert jax.config.read("jax_cpu_enable_async_dispatch")


# A learner thread 10 nice levels below its maker runs large jitted programs; how the process's CPU time splits by nice value.
PRIORITY_SCRIPT = """
import os, sys, threading
from ipk_jax import compile_cache
compile_cache.configure_xla_flags(robot=sys.argv[1] == "robot")
import jax, jax.numpy as jnp
from ipk_jax.robot.learner import Learner
if sys.argv[1] != "robot":
    Learner.lower_pool = False

@jax.jit
def heavy(x, w):
    for _ in range(20):
        x = jnp.tanh(x @ w)
    return x

def cpu_by_nice():
    out = {}
    for tid in os.listdir("/proc/self/task"):
        stat = open(f"/proc/self/task/{tid}/stat").read()
        f = stat[stat.rindex(")") + 2 :].split()
        out[int(f[16])] = out.get(int(f[16]), 0) + int(f[11]) + int(f[12])
    return out

w = jnp.full((384, 384), 1e-3)
heavy(w, w).block_until_ready()
learner = Learner(lambda x, t, k, s: (heavy(x, w), {}), w, 0, nice_below=10)
before = cpu_by_nice()
for i in range(40):
    learner.put(None, None, i)
learner.wait(60.0)
after = cpu_by_nice()  # the learner thread is alive still, waiting on its queue
learner.close()
ticks = {n: after.get(n, 0) - before.get(n, 0) for n in after}
print(jax.config.read("jax_cpu_enable_async_dispatch"), sum(v for n, v in ticks.items() if n >= learner.nice) / max(1, sum(ticks.values())))
"""


@pytest.mark.parametrize("setup", ["robot", "default"])
def test_a_robot_process_runs_the_learners_programs_at_the_learners_priority(setup):
    """With `--learner-nice 10`: `train real` turns asynchronous dispatch off and the learner lowers XLA's pool: the CPU time
    of the learner's programs is then spent at its nice. With JAX as it comes, almost none is."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", PRIORITY_SCRIPT, setup], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    async_dispatch, share = out.stdout.split()
    if setup == "robot":
        assert async_dispatch == "False" and float(share) >= 0.9
    else:
        assert async_dispatch == "True" and float(share) <= 0.2


# ------------------------------------------------------------------ a resumed run's prior, every command
def run_with_a_checkpoint(path, cmd):
    """A run directory of `cmd` with a (committed, empty) checkpoint and no prior.json."""
    from ipk_jax.records import to_jsonable

    (path / CHECKPOINTS / "1").mkdir(parents=True)
    (path / CHECKPOINTS / "1" / "COMMITTED").touch()
    (path / "config.json").write_text(json.dumps(to_jsonable(cmd)))
    return path


@pytest.mark.parametrize(
    "name,prior",  # a gym run acts on no prior: only a damaged one is refused
    [("sim", "missing"), ("sim", "damaged"), ("gym", "damaged"), ("real", "missing"), ("real", "damaged")],
)
def test_resume_refuses_a_missing_or_damaged_prior_before_anything_runs(tmp_path, capsys, monkeypatch, name, prior):
    from ipk_jax import runs, train
    from ipk_jax.runs import COMMANDS

    monkeypatch.setattr(runs, "execute", lambda *a: pytest.fail("the run went on to be built"))
    path = run_with_a_checkpoint(tmp_path / "run", COMMANDS[name](**({"env": "Pendulum-v1"} if name == "gym" else {})))
    if prior == "damaged":
        (path / "prior.json").write_text('{"table": [[0, 1]]}')
    with pytest.raises(SystemExit) as exit_:
        train.main([name, "--resume", str(path)])
    err = capsys.readouterr().err
    words = "is missing" if prior == "missing" else "the prior table must be 4x2 finite numbers"
    assert exit_.value.code == 2 and f"error: --resume {path}: {path / 'prior.json'}" in err and words in err, err
    assert err.count("\n") == 1, err
