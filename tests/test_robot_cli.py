"""The real-robot command line as a user runs it (`python -m ipk_jax.robot.runner`, the same
`RealCommand` that `python -m ipk_jax.train real` parses), on the simulated camera and firmware.
The subprocess renders without MUJOCO_GL set (the loop picks EGL itself) and loads the env step
from the shared compilation cache."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from ipk_jax.records import read_csv_rows


def real(*args, timeout=600, gl=True):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if not gl:
        env.pop("MUJOCO_GL", None)
        env.pop("DISPLAY", None)
    return subprocess.run(
        [sys.executable, "-m", "ipk_jax.robot.runner", *args], capture_output=True, text=True, timeout=timeout, env=env
    )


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
    out = real("--camera", str(tmp_path / "none.avi"), "--port", "/dev/null", timeout=120)
    assert out.returncode == 4 and "cannot open camera" in out.stderr
    out = real("--resume", str(tmp_path), timeout=120)
    assert out.returncode == 2 and "not a run directory" in out.stderr


def test_bad_input_fails_fast_with_a_clear_message_in_process(tmp_path, capsys):
    from ipk_jax.robot.runner import main

    def code_and_stderr(*args):
        with pytest.raises(SystemExit) as exit_:
            main(list(args))
        return exit_.value.code, capsys.readouterr().err

    code, err = code_and_stderr("--camera", "0", "--port", "sim")
    assert code == 2 and "go together" in err
    code, err = code_and_stderr("--camera", str(tmp_path / "none.avi"), "--port", "/dev/null")
    assert code == 4 and "cannot open camera" in err
    code, err = code_and_stderr("--resume", str(tmp_path))
    assert code == 2 and "not a run directory" in err


@pytest.mark.slow  # a subprocess run of what tests/test_robot.py covers in-process
def test_sim_backed_real_run_from_the_command_line(tmp_path):
    prior = tmp_path / "prior.json"
    prior.write_text(json.dumps({"table": [[0, 1], [-1, 0], [0, 1], [-1, 0]]}))
    run = tmp_path / "run"
    out = real(
        "--camera",
        "sim",
        "--port",
        "sim",
        "--episodes",
        "2",
        "--env.task-length",
        "5",
        "--prior.table",
        str(prior),
        "--driver.min-interval-s",
        "0",
        "--run.dir",
        str(run),
        gl=False,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    rows = read_csv_rows(run / "episodes.csv")
    assert [r["episode"] for r in rows] == [0, 1]
    assert "episode 1:" in out.stdout and (run / "checkpoints" / "2").is_dir()
