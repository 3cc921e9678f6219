"""The sweep: one vmapped, sharded program equals the separate runs (slow: two MJX compiles)."""
from __future__ import annotations

import csv
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ipk_jax.sweep import SweepCommand, config_name, make_sweep, run_sweep, stack_params
from ipk_jax.train import SimCommand

from test_cli import TINY_IPK


def tiny_sweep(tmp_path, **kw):
    import tyro

    sim = tyro.cli(SimCommand, args=TINY_IPK + ["--train.epochs", "1", "--run.dir", str(tmp_path), "--run.no-progress"])
    return SweepCommand(d0=(-3.0, -1.0), zeta=(0.2, 0.8), zeta_rule="fixed", seeds=1, sim=sim, **kw)


@pytest.mark.slow
def test_two_by_two_sweep_equals_four_separate_runs(tmp_path):
    cmd = tiny_sweep(tmp_path)
    run_sweep(cmd)
    table = np.asarray(__import__("json").loads((tmp_path / "prior.json").read_text())["table"])
    trainer, _, _, _ = make_sweep(cmd, table)
    single_epoch = jax.jit(trainer.epoch)
    points = cmd.grid()
    assert len(points) == 4
    params = stack_params(trainer.algo, points)
    for i, p in enumerate(points):
        state = jax.jit(trainer.init)(jax.random.key(cmd.sim.run.seed + p["seed"]), jax.tree.map(lambda x: x[i], params))
        _, metrics = single_epoch(state)
        row = next(csv.DictReader(open(tmp_path / config_name(p) / f"seed{p['seed']}" / "metrics.csv")))
        for name in ("train_return", "zeta_bas", "kl", "critic_loss", "mean_reward"):
            assert float(row[name]) == pytest.approx(float(metrics[name]), rel=2e-3, abs=2e-3, nan_ok=True), (p, name)
        assert float(row["zeta_bas"]) == pytest.approx(p["zeta"])
    assert (tmp_path / "summary.csv").exists() and (tmp_path / "sweep_train_return.png").stat().st_size > 0


@pytest.mark.slow
def test_sweep_shards_across_two_host_devices(tmp_path):
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2")
    args = [sys.executable, "-m", "ipk_jax.sweep", "--d0", "-3", "-1", "--zeta-rule", "fixed", "--zeta", "0.5",
            "--seeds", "1"] + [f"--sim.{a[2:]}" if a.startswith("--") else a for a in TINY_IPK] + [
            "--sim.train.epochs", "1", "--sim.run.dir", str(tmp_path), "--sim.run.no-progress"]
    out = subprocess.run(args, capture_output=True, text=True, env=env, timeout=1200)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "on 2 device(s)" in out.stdout
    assert len(list(csv.DictReader(open(tmp_path / "summary.csv")))) == 2
