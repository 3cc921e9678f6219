"""python -m ipk_jax.eval: deterministic playback, its CSV, an MP4 read back frame by frame, and
arguments refused before anything is written."""

from __future__ import annotations

import csv
import json
import pathlib

import pytest
from test_api import gym_run

PRIOR = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "results" / "prior.json"


@pytest.fixture
def basic_run(tmp_path, env):
    """A basic run on the session's env (its config, so the eval shares the compiled step)."""
    from ipk_jax.commands import SimCommand
    from ipk_jax.rundir import RunDir

    run = RunDir(tmp_path / "basic")
    run.write_json("config.json", SimCommand(algo="basic", env=env.config))
    run.write_json("prior.json", {"table": json.loads(PRIOR.read_text())["table"]})
    return run.path


def test_video_of_the_tip_camera_and_side_view_reads_back(basic_run, tmp_path, capsys):
    import cv2

    from ipk_jax.eval import main

    video = tmp_path / "out" / "play.mp4"
    main([str(basic_run), "--episodes", "2", "--max-steps", "3", "--video", str(video)])
    rows = list(csv.DictReader(open(basic_run / "eval-fused.csv")))
    assert [int(r["task_length"]) for r in rows] == [3, 3] and {r["outcome"] for r in rows} <= {
        "stopped",
        "lost",
        "finished",
    }
    assert "mean return" in capsys.readouterr().out
    cap = cv2.VideoCapture(str(video))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    assert len(frames) == 6 and frames[0].shape == (480, 1280, 3)  # two 640x480 views side by side
    tip, side = frames[0][:, :640].astype(int), frames[0][:, 640:].astype(int)  # BGR
    ring = (tip[..., 1] > 180) & (tip[..., 0] < 110) & (tip[..., 2] < 110)  # the green ring round the target
    assert ring.sum() > 30 and abs(ring.nonzero()[1].mean() - 320) < 120
    assert side.std() > 5 and not (tip == side).all()


def test_gym_playback_writes_its_csv(tmp_path, capsys):
    from ipk_jax.eval import main

    path, _ = gym_run(tmp_path)
    main([str(path), "--episodes", "2", "--max-steps", "5", "--csv", str(tmp_path / "e.csv")])
    rows = list(csv.DictReader(open(tmp_path / "e.csv")))
    assert [r["episode"] for r in rows] == ["0", "1"] and all(r["task_length"] == "5" for r in rows)


@pytest.mark.parametrize(
    "args,message",
    [
        (["--camera", "top"], "--camera must be one of"),
        (["--policy", "actor"], "actor"),
        (["--episodes", "0"], "--episodes must be >= 1"),
        (["--video", "x.avi"], "--video must name an .mp4"),
    ],
)
def test_bad_arguments_stop_before_anything_is_written(tmp_path, capsys, args, message):
    from ipk_jax.eval import main

    path, _ = gym_run(tmp_path)
    before = sorted(tmp_path.rglob("*"))
    with pytest.raises(SystemExit) as stop:
        main([str(path), *args])
    assert stop.value.code == 2 and message in capsys.readouterr().err
    assert sorted(tmp_path.rglob("*")) == before


def test_a_caption_is_drawn_once_on_a_dark_box_readable_on_any_background():
    import numpy as np

    from ipk_jax.eval import TEXT, put_text

    for background in (0, 128, 255):
        img = np.full((60, 400, 3), background, np.uint8)
        put_text(img, "IPK-MBPO  episode 1/3", (10, 24))
        changed = np.argwhere(np.any(img != background, axis=-1))
        (top, left), (bottom, right) = changed.min(0), changed.max(0)
        box = img[top : bottom + 1, left : right + 1]
        text = np.all(np.abs(box.astype(int) - np.array(TEXT)) < 60, axis=-1)
        dark = np.all(box < 40, axis=-1)
        assert bottom - top < 30 and right > 150  # one line of text, not a second, offset copy
        assert 0.03 < text.mean() < 0.5 and dark.mean() > 0.4 and (text | dark).mean() > 0.7, background
