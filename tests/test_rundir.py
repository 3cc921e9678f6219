"""Run directory: metrics CSV + TensorBoard logging, resume, and plots."""

from __future__ import annotations

import csv
import json
import struct

import numpy as np
import pytest

from ipk_jax.metrics_log import MetricsLogger
from ipk_jax.plot import mean_spread, plot_curves
from ipk_jax.records import read_csv_rows
from ipk_jax.rundir import RunDir

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def read_tb_scalars(tb_dir) -> list[tuple[str, int, float]]:
    """(tag, step, value) of every scalar in the event files (TFRecord framing, no tensorboard needed)."""
    from tensorboardX.proto import event_pb2

    out = []
    for path in sorted(tb_dir.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        pos = 0
        while pos < len(data):
            (length,) = struct.unpack("<Q", data[pos : pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12 : pos + 12 + length])
            pos += 12 + length + 4
            for v in event.summary.value:
                out.append((v.tag, event.step, v.simple_value))
    return out


def test_rundir_existing_behaviour(tmp_path):
    run = RunDir.create(tmp_path, "sac-sim")
    assert run.path.parent == tmp_path and run.path.name.startswith("sac-sim-")
    assert RunDir.create(tmp_path, "sac-sim").path != run.path
    run.write_json("config.json", {"a": np.float32(1.5), "p": tmp_path})
    assert json.loads((run.path / "config.json").read_text()) == {"a": 1.5, "p": str(tmp_path)}
    run.write_csv("x.csv", [{"a": 1, "b": 2}])
    assert (run.path / "x.csv").read_text().splitlines() == ["a,b", "1,2"]


def test_metrics_logger_union_keys_and_tensorboard(tmp_path):
    run = RunDir(tmp_path / "run")
    with MetricsLogger(run) as log:
        log.log({"epoch": 0, "env_steps": 1000, "loss": np.float32(0.5)})
        log.log({"epoch": 1, "env_steps": 2000, "loss": 0.1 + 0.2, "eval_return": -12.25, "note": "ok"})
        log.log({"epoch": 2, "env_steps": 3000, "done": True})
    with open(run.path / "metrics.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["epoch", "env_steps", "loss", "eval_return", "note", "done"]
    assert rows[1] == ["0", "1000", "0.5", "", "", ""]
    assert rows[3] == ["2", "3000", "", "", "", "True"]
    back = read_csv_rows(run.path / "metrics.csv")
    assert back[1] == {"epoch": 1, "env_steps": 2000, "loss": 0.1 + 0.2, "eval_return": -12.25, "note": "ok"}
    assert back[2]["done"] is True
    assert not [p for p in run.path.iterdir() if ".tmp-" in p.name]

    scalars = read_tb_scalars(run.path / "tb" / "metrics")
    assert ("eval/return", 2000, -12.25) in scalars
    assert ("train/loss", 1000, 0.5) in scalars
    assert not any(tag.endswith(("env_steps", "note")) for tag, _, _ in scalars)


def test_tensorboard_tags_are_grouped_nan_is_absent_and_the_settings_are_hyperparameters(tmp_path):
    from tensorboardX.proto import event_pb2

    from ipk_jax.metrics_log import tb_tag

    assert [
        tb_tag(k)
        for k in (
            "eval_actor_return",
            "train_return",
            "critic_loss",
            "alpha",
            "model_holdout_loss",
            "rollout_length",
            "kl",
            "zeta_bas",
            "steps_per_s",
        )
    ] == [
        "eval/actor_return",
        "train/return",
        "sac/critic_loss",
        "sac/alpha",
        "model/holdout_loss",
        "model/rollout_length",
        "ipk/kl",
        "ipk/zeta_bas",
        "train/steps_per_s",
    ]
    run = RunDir(tmp_path / "run")
    run.write_json("config.json", {"algo": "ipk", "ipk": {"zeta": {"d0": -1.5}}, "sac": {"hidden": [32, 32]}})
    with MetricsLogger(run) as log:
        log.log({"env_steps": 100, "critic_loss": float("nan"), "alpha": float("inf"), "eval_return": 3.0})
        log.log({"env_steps": 200, "critic_loss": 0.25, "alpha": 0.5, "eval_return": 4.0})
    scalars = read_tb_scalars(run.path / "tb" / "metrics")
    assert [(t, s) for t, s, _ in scalars if t.startswith("sac/")] == [("sac/critic_loss", 200), ("sac/alpha", 200)]
    assert [s for t, s, _ in scalars if t == "eval/return"] == [100, 200]
    assert np.isnan(read_csv_rows(run.path / "metrics.csv")[0]["critic_loss"])  # the CSV keeps the record
    data = b"".join(p.read_bytes() for p in (run.path / "tb" / "metrics").glob("events.out.tfevents.*"))
    assert b"ipk.zeta.d0" in data and b"sac.hidden" in data  # hparams and the text table
    plugins = set()
    pos = 0
    while pos < len(data):
        (length,) = struct.unpack("<Q", data[pos : pos + 8])
        event = event_pb2.Event.FromString(data[pos + 12 : pos + 12 + length])
        pos += 12 + length + 4
        plugins |= {v.metadata.plugin_data.plugin_name for v in event.summary.value}
    assert {"hparams", "text"} <= plugins


def test_wandb_gets_the_grouped_metrics_and_settings_and_a_resume_continues_its_run(tmp_path, monkeypatch):
    import sys
    import types

    runs = []

    class FakeRun:
        def __init__(self, **kw):
            self.kw, self.logged, self.finished = kw, [], False
            runs.append(self)

        def log(self, data, step):
            self.logged.append((step, data))

        def finish(self):
            self.finished = True

    monkeypatch.setitem(sys.modules, "wandb", types.SimpleNamespace(init=lambda **kw: FakeRun(**kw)))
    (tmp_path / "config.json").write_text(json.dumps({"algo": "sac", "sac": {"gamma": 0.99}}))
    with MetricsLogger(tmp_path, tensorboard=False, wandb=True) as logger:
        logger.log({"env_steps": 1000, "eval_return": 12.5, "actor_loss": float("nan"), "epoch": 1})
    with MetricsLogger(tmp_path, tensorboard=False, wandb=True, resume=True, resume_step=1000) as logger:
        logger.log({"env_steps": 2000, "eval_return": 13.0, "actor_loss": -1.0, "epoch": 2})
    first, resumed = runs
    assert first.kw["config"] == {"algo": "sac", "sac.gamma": 0.99} and first.kw["project"] == "ipk-jax"
    assert first.kw["id"] == resumed.kw["id"] and resumed.kw["resume"] == "allow"  # the same W&B run
    assert first.logged == [(1000, {"eval/return": 12.5, "train/epoch": 1.0})]  # NaN left out, tags grouped
    assert resumed.logged[0][0] == 2000 and resumed.logged[0][1]["sac/actor_loss"] == -1.0
    assert first.finished and resumed.finished


def test_run_wandb_without_wandb_installed_is_refused_by_name(monkeypatch):
    import importlib.util

    from ipk_jax.commands import RunConfig

    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else object())
    with pytest.raises(ValueError, match=r"run\.wandb: wandb is not installed"):
        RunConfig(wandb=True)


def test_metrics_logger_rejects_arrays(tmp_path):
    log = MetricsLogger(tmp_path, tensorboard=False)
    with pytest.raises(TypeError, match="scalars"):
        log.log({"env_steps": 1, "q": np.zeros(3)})
    log.close()


def test_metrics_logger_resume_continues_file(tmp_path):
    log = MetricsLogger(tmp_path, tensorboard=False)
    for i in range(4):
        log.log({"env_steps": (i + 1) * 100, "r": float(i)})
    log.close()

    log = MetricsLogger(tmp_path, resume=True, tensorboard=False)
    assert [r["env_steps"] for r in log.rows] == [100, 200, 300, 400]
    log.log({"env_steps": 500, "r": 4.0, "extra": 1})
    log.close()
    rows = read_csv_rows(tmp_path / "metrics.csv")
    assert [r["env_steps"] for r in rows] == [100, 200, 300, 400, 500]
    assert rows[-1]["extra"] == 1 and "extra" not in rows[0]

    # resuming from a checkpoint taken at env_steps=200 drops the rows logged after it
    log = MetricsLogger(tmp_path, resume=True, resume_step=200)
    assert [r["env_steps"] for r in read_csv_rows(tmp_path / "metrics.csv")] == [100, 200]
    log.log({"env_steps": 300, "r": 9.0})
    log.close()
    assert [r["r"] for r in read_csv_rows(tmp_path / "metrics.csv")] == [0.0, 1.0, 9.0]

    fresh = MetricsLogger(tmp_path, tensorboard=False)  # no resume: starts over
    fresh.log({"env_steps": 1})
    fresh.close()
    assert read_csv_rows(tmp_path / "metrics.csv") == [{"env_steps": 1}]


def write_run(path, xs, ys, key="eval_return"):
    log = MetricsLogger(path, tensorboard=False)
    for x, y in zip(xs, ys):
        log.log({"env_steps": x, key: y, "loss": 1.0 / (x + 1)})
    log.close()
    return path / "metrics.csv"


def test_plot_curves(tmp_path):
    csv_path = write_run(tmp_path, [0, 10, 20], [1.0, 2.0, 1.5])
    png = plot_curves(csv_path, tmp_path / "plots" / "curves.png", ys=("eval_return", "loss", "absent"), title="t")
    data = png.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 1000
    assert [p.name for p in png.parent.iterdir()] == ["curves.png"]  # no temp file left


def test_mean_spread_aligns_runs_on_the_x_range_they_share(tmp_path):
    a = [write_run(tmp_path / f"a{s}", [0, 10, 20, 30], np.arange(4) + s) for s in range(3)]
    b = [write_run(tmp_path / "b0", [0, 5, 20], [0.0, 1.0, 4.0]), write_run(tmp_path / "b1", [0, 20], [2.0, 2.0])]
    s = mean_spread(a, "env_steps", "eval_return")
    assert s["n"] == 3 and list(s["x"]) == [0, 10, 20, 30]
    np.testing.assert_allclose(s["mean"], [1, 2, 3, 4])
    np.testing.assert_allclose(s["max"] - s["min"], 2)
    s = mean_spread(b, "env_steps", "eval_return")  # different x grids: interpolated
    assert list(s["x"]) == [0, 5, 20]
    np.testing.assert_allclose(s["mean"], [1.0, 1.5, 3.0])
