"""The real-robot command line as a user runs it (`python -m ipk_jax.train real`), on the simulated
camera and firmware.
The subprocess renders without MUJOCO_GL set (the loop picks EGL itself) and loads the env step
from the shared compilation cache."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest

from ipk_jax.records import read_csv_rows

TABLE = [[0, 1], [-1, 0], [0, 1], [-1, 0]]  # the simulator's calibrated prior


def real_env(gl=True) -> dict:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if not gl:
        env.pop("MUJOCO_GL", None)
        env.pop("DISPLAY", None)
    return env


def real(*args, timeout=600, gl=True):
    return subprocess.run(
        [sys.executable, "-m", "ipk_jax.train", "real", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=real_env(gl),
    )


def sim_flags(tmp_path, episodes: int, task_length: int) -> list[str]:
    prior = tmp_path / "prior.json"
    prior.write_text(json.dumps({"table": TABLE}))
    return [
        *("--camera", "sim", "--port", "sim", "--episodes", str(episodes)),
        *("--env.task-length", str(task_length), "--prior.table", str(prior)),
        *("--driver.min-interval-s", "0", "--run.dir", str(tmp_path / "run")),
    ]


def test_help_lists_every_component():
    out = real("--help")
    assert out.returncode == 0, out.stderr
    for field in (
        "--camera",
        "--port",
        "--algo",
        "--episodes",
        "--detector.hue-ranges",
        "--detector.circularity",
        "--driver.timeout-s",
        "--driver.travel",
        "--safety.frame-timeout-s",
        "--prior.drive-steps",
        "--env.mode",
        "--sac.gamma",
        "--resume",
        "--init-from",
        "--calibrate-only",
    ):
        assert field in out.stdout, field


@pytest.mark.slow  # three process starts; the same cases through `main` in-process below
def test_bad_input_fails_fast_with_a_clear_message(tmp_path):
    out = real("--camera", "0", "--port", "sim", timeout=120)
    assert out.returncode == 2 and "go together" in out.stderr
    out = real(
        "--camera", str(tmp_path / "none.avi"), "--port", "/dev/null", "--env.target-motion", "clock",
        "--run.root", str(tmp_path), timeout=120,
    )  # fmt: skip
    assert out.returncode == 4 and "cannot open camera" in out.stderr
    out = real("--resume", str(tmp_path), timeout=120)
    assert out.returncode == 2 and "not a run directory" in out.stderr


def test_bad_input_fails_fast_with_a_clear_message_in_process(tmp_path, capsys):
    from ipk_jax.train import main

    def code_and_stderr(*args):
        with pytest.raises(SystemExit) as exit_:
            main(["real", *args])
        return exit_.value.code, capsys.readouterr().err

    code, err = code_and_stderr("--camera", "0", "--port", "sim")
    assert code == 2 and "go together" in err
    code, err = code_and_stderr(
        "--camera", str(tmp_path / "none.avi"), "--port", "/dev/null", "--env.target-motion", "clock",
        "--run.root", str(tmp_path / "runs"),
    )  # fmt: skip
    assert code == 4 and "cannot open camera" in err
    code, err = code_and_stderr("--resume", str(tmp_path))
    assert code == 2 and "not a run directory" in err


@pytest.mark.slow  # a subprocess run of what tests/test_robot.py covers in-process
def test_sim_backed_real_run_from_the_command_line(tmp_path):
    run = tmp_path / "run"
    out = real(*sim_flags(tmp_path, episodes=2, task_length=5), gl=False)
    assert out.returncode == 0, out.stderr[-3000:]
    rows = read_csv_rows(run / "episodes.csv")
    assert [r["episode"] for r in rows] == [0, 1]
    assert "episode 1:" in out.stdout and (run / "checkpoints" / "2").is_dir()


@pytest.mark.slow  # a process start; tests/test_robot.py sends the same signal in-process, mid-episode
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_stops_a_real_run_calmly_and_it_resumes(tmp_path, signum):
    """Sent once the first episode's line is out (the next one starting): the motors stop and
    return to zero, the last episode (finished, or the one cut short) is saved, the resume line
    printed, exit 128 + signum; the run resumes from there."""
    from ipk_jax import checkpoint
    from ipk_jax.robot.command import RealCommand
    from ipk_jax.robot.session import checked

    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ipk_jax.train", "real", *sim_flags(tmp_path, episodes=4, task_length=20)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=real_env(),
    )
    try:
        for line in proc.stdout:
            if line.startswith("episode 0:"):
                proc.send_signal(signum)
                break
        out, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
    name = signal.Signals(signum).name
    assert proc.returncode == 128 + signum, err[-3000:]
    assert f"terminated by {name}: motors stopped (STOP acknowledged), returned to zero" in err, err
    assert f"terminated by {name}; continue with: python -m ipk_jax.train real --resume {run}" in err, err
    assert "Traceback" not in err, err
    rows = read_csv_rows(run / "episodes.csv")
    meta = checkpoint.read_metadata(run / "checkpoints")
    assert 1 <= len(rows) <= 2 and [r["episode"] for r in rows] == list(range(len(rows)))
    assert meta["episodes"] == len(rows) and meta["env_steps"] == rows[-1]["env_steps"]
    assert checked(RealCommand(resume=run, episodes=4)).resume == run
