"""The sweep on the engine (`ipk_jax.family`): one vmapped, sharded program equals the separate
runs; on the CPU a lax.map over chunks that keeps jaxlib's batched Cholesky inline (the MJX tests
are slow: they compile MJX)."""

from __future__ import annotations

import csv
import dataclasses
import os
import re
import socket
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_cli import TINY_IPK
from test_evaluation import SMALL, trainer_for
from toy import ToyEnv

from ipk_jax import family
from ipk_jax.commands import SimCommand
from ipk_jax.family import Layout, chunk_size, laid_out, lapack_inline_batch, process_share
from ipk_jax.loops.sim import TrainConfig
from ipk_jax.sweep import SweepCommand, config_name, members_of, run_sweep

NV = 40  # the robot's MJX nv: every env step factors NV x NV matrices


def tiny_sweep(tmp_path, **kw):
    import tyro

    sim = tyro.cli(SimCommand, args=TINY_IPK + ["--train.epochs", "1", "--run.dir", str(tmp_path), "--run.no-progress"])
    return SweepCommand(d0=(-3.0, -1.0), zeta=(0.2, 0.8), zeta_rule="fixed", seeds=1, sim=sim, **kw)


@pytest.mark.slow
def test_two_by_two_sweep_in_two_chunks_equals_four_separate_runs(tmp_path):
    cmd = tiny_sweep(tmp_path, chunk=2)  # a lax.map over 2 vmapped chunks of 2
    run_sweep(cmd)
    table = np.asarray(__import__("json").loads((tmp_path / "prior.json").read_text())["table"])
    env = family.local_env(cmd.sim.env)
    points = cmd.grid()
    assert len(points) == 4
    for p, m in zip(points, members_of(cmd, points)):  # each configuration's own `train sim` run
        own = family.own_trainer(m, env, table)
        _, metrics = jax.jit(own.epoch)(jax.jit(own.init)(jax.random.key(cmd.sim.run.seed + p["seed"])))
        row = next(csv.DictReader(open(tmp_path / config_name(p) / f"seed{p['seed']}" / "metrics.csv")))
        for name in ("train_return", "zeta_bas", "kl", "critic_loss", "mean_reward"):
            assert float(row[name]) == pytest.approx(float(metrics[name]), rel=2e-3, abs=2e-3, nan_ok=True), (p, name)
        assert float(row["zeta_bas"]) == pytest.approx(p["zeta"])
    assert (tmp_path / "summary.csv").exists() and (tmp_path / "sweep_kl.png").stat().st_size > 0
    assert not (tmp_path / "sweep_train_return.png").exists()  # no episode ends in one 16-step epoch


@pytest.mark.slow  # compiles the MJX epoch and its evaluation
def test_fixed_zeta_beside_the_dual_rule_runs_in_one_program_and_is_evaluated(tmp_path):
    import tyro

    args = TINY_IPK + ["--train.epochs", "1", "--train.eval-episodes", "1", "--run.dir", str(tmp_path)]
    sim = tyro.cli(SimCommand, args=args + ["--run.no-progress"])
    cmd = SweepCommand(d0=(-3.0,), fixed_zeta=(0.2,), seeds=1, sim=sim)
    points = cmd.grid()
    assert points == [{"d0": -3.0, "zeta": None, "seed": 0}, {"d0": -1.5, "zeta": 0.2, "seed": 0}]
    assert len(family.group(members_of(cmd, points))) == 1  # a fixed ζ joins the dual rule's program
    run_sweep(cmd)
    summary = list(csv.DictReader(open(tmp_path / "summary.csv")))
    assert [(r["config"], r["d0"], r["zeta_rule"]) for r in summary] == [
        ("d0-3", "-3.0", "dual"),
        ("d0-1.5_zeta0.2", "-1.5", "fixed"),
    ]
    for r in summary:  # the comparison's three evaluations, after every epoch
        for y in ("eval_return", "eval_actor_return", "eval_prior_return"):
            assert np.isfinite(float(r[f"final_{y}"])) and float(r[f"auc_{y}"]) == float(r[f"final_{y}"]), (r, y)
    assert float(summary[1]["final_zeta_bas"]) == pytest.approx(0.2)
    assert float(summary[0]["final_zeta_bas"]) != pytest.approx(0.2)
    with pytest.raises(ValueError, match="fixed_zeta goes beside the dual or tanh rule"):
        SweepCommand(zeta_rule="fixed", fixed_zeta=(0.2,))


@pytest.mark.slow
def test_sweep_shards_across_two_host_devices(tmp_path):
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2")
    args = (
        [
            sys.executable,
            "-m",
            "ipk_jax.sweep",
            "--d0",
            "-3",
            "-1",
            "--zeta-rule",
            "fixed",
            "--zeta",
            "0.5",
            "--seeds",
            "1",
        ]
        + [f"--sim.{a[2:]}" if a.startswith("--") else a for a in TINY_IPK]
        + ["--sim.train.epochs", "1", "--sim.run.dir", str(tmp_path), "--sim.run.no-progress"]
    )
    out = subprocess.run(args, capture_output=True, text=True, env=env, timeout=1200)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "on 2 device(s)" in out.stdout
    assert len(list(csv.DictReader(open(tmp_path / "summary.csv")))) == 2


# --------------------------------------------------------------------------- the CPU path


class FactoringToyEnv(ToyEnv):
    """The toy env whose step and reset each factor an NV x NV matrix, as MJX's step does (and its
    autoreset twice, independently): the batched CPU Cholesky of benchmarks/xla_cpu_hang_repro.py."""

    def _factor(self, obs):
        m = (2.0 + jnp.tanh(obs[0])) * jnp.eye(NV) + 0.01 * jnp.ones((NV, NV))
        return 1e-6 * jnp.linalg.cholesky(m)[-1, -1]

    def reset(self, key):
        state = super().reset(key)
        return state.replace(obs=state.obs.at[2].add(self._factor(state.obs)))

    def step(self, state, action):
        state, obs, reward, terminated, truncated, info = super().step(state, action)
        return state, obs, reward + self._factor(obs), terminated, truncated, info


def cholesky_batches(lowered) -> list[int]:
    """Matrices per call of every lapack potrf custom call in a lowered program."""
    shapes = re.findall(r"lapack_[sd]potrf_ffi.*?\(tensor<([0-9x]+)x[a-z0-9]+>", lowered.as_text())
    return [int(np.prod([int(d) for d in shape.split("x")[:-2]])) for shape in shapes]


def test_inline_batch_and_chunks_follow_jaxlibs_split_rule():
    # jaxlib 0.10 splits batch x floor(n^3/3) >= 200000 into chunks of >= ceil(200000 / floor(n^3/3))
    assert lapack_inline_batch(NV) == 10 and lapack_inline_batch(20) == 76 and lapack_inline_batch(100) == 1
    assert chunk_size(0, "cpu", NV, 1, 16) == 10 and chunk_size(0, "cpu", NV, 2, 16) == 5
    assert chunk_size(0, "gpu", NV, 2, 64) == 64 and chunk_size(3, "cpu", NV, 2, 16) == 3
    assert chunk_size(6, "cpu", NV, 2, 4) == 6  # only 4 runs: the chunk of 4 x 2 matrices is inline
    with pytest.raises(ValueError, match=r"chunk=6: .*chunk x sim.train.num_envs must be <= 10"):
        chunk_size(6, "cpu", NV, 2, 16)
    with pytest.raises(ValueError, match=r"sim.train.num_envs=11: "):
        chunk_size(0, "cpu", NV, 11, 16)
    with pytest.raises(ValueError, match="chunk must be >= 0"):
        SweepCommand(chunk=-1)


def test_a_cpu_chunk_past_the_inline_path_stops_before_anything_is_written(tmp_path):
    if jax.local_devices()[0].platform != "cpu":
        pytest.skip("the limit is the CPU's")
    cmd = dataclasses.replace(tiny_sweep(tmp_path / "run"), seeds=2, chunk=6)  # 6 runs x 2 envs = 12 matrices > 10
    with pytest.raises(ValueError, match=r"chunk=6: .*<= 10"):
        run_sweep(cmd)
    assert not (tmp_path / "run").exists()


def test_the_sweep_refuses_sim_settings_it_would_ignore():
    with pytest.raises(ValueError, match=r"sim\.algo='sac': a sweep trains IPK-MBPO"):
        SweepCommand(sim=SimCommand(algo="sac"))
    with pytest.raises(ValueError, match=r"sim\.resume: a sweep does not resume"):
        SweepCommand(sim=SimCommand(resume="runs/old"))


def test_layout_pads_least_and_process_shares_cover_every_configuration_once():
    assert Layout.of(16, 1, 10) == Layout(2, 8) and Layout.of(11, 1, 5) == Layout(3, 4)
    assert Layout.of(16, 2, 10) == Layout(1, 16) and Layout.of(64, 1, 64) == Layout(1, 64)
    assert Layout(3, 4).pad(list(range(11))) == list(range(11)) + [10]
    points = list(range(7))
    shares = [process_share(points, i, 3) for i in range(3)]
    assert shares == [[0, 1, 2], [3, 4], [5, 6]]
    with pytest.raises(ValueError, match="2 configurations for 3 processes"):
        process_share(points[:2], 0, 3)
    with pytest.raises(ValueError, match="go together"):
        SweepCommand(coordinator="localhost:1234")


def test_cpu_sweep_runs_in_chunks_that_keep_the_cholesky_inline_and_equals_separate_runs():
    """11 runs of 2 envs: one vmap would factor 22 matrices at once (which can deadlock); the CPU
    layout is 3 chunks of 4 (one row of padding), 8 matrices a call, and each run's epoch equals
    its separate run."""
    learn = dataclasses.replace(SMALL["sac_algo"], initial_exploration=4, learning_starts=4)
    trainer = trainer_for(
        "sac", env=FactoringToyEnv(), sac_algo=learn, train=TrainConfig(steps_per_epoch=8, num_envs=2, eval_episodes=0)
    )
    runs, devices = 11, jax.local_devices()[:1]
    layout = Layout.of(runs, 1, chunk_size(0, "cpu", NV, 2, runs))
    assert layout == Layout(3, 4)
    init, epoch, _, sharding = laid_out(trainer, layout, devices)
    keys = jnp.stack([jax.random.key(i) for i in layout.pad(list(range(runs)))])
    state = init(jax.device_put(layout.grid(keys), sharding))
    batches = cholesky_batches(epoch.lower(state))
    assert batches and max(batches) == 4 * 2 <= lapack_inline_batch(NV)
    whole = Layout.of(runs, 1, runs)  # the GPU layout, only lowered here
    whole_init, whole_epoch, _, _ = laid_out(trainer, whole, devices)
    whole_state = jax.eval_shape(whole_init, whole.grid(jnp.stack([jax.random.key(i) for i in range(runs)])))
    assert max(cholesky_batches(whole_epoch.lower(whole_state))) == runs * 2

    _, metrics = epoch(state)
    metrics = Layout.flat(jax.device_get(metrics))
    single_init, single_epoch = jax.jit(trainer.init), jax.jit(trainer.epoch)
    for i in (0, 5, runs - 1):  # first chunk, middle chunk, last real row before the padding
        _, single = single_epoch(single_init(jax.random.key(i)))
        for name in ("mean_reward", "critic_loss", "update_steps"):
            np.testing.assert_allclose(metrics[name][i], single[name], rtol=2e-3, atol=2e-3, err_msg=f"{name} run {i}")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # two processes compile the MJX sweep epoch (minutes on 2 cores)
def test_two_processes_each_run_their_share_and_process_zero_writes_the_summary(tmp_path):
    port = free_port()
    sim = [f"--sim.{a[2:]}" if a.startswith("--") else a for a in TINY_IPK]
    args = [
        sys.executable,
        "-m",
        "ipk_jax.sweep",
        "--d0",
        "-3",
        "-2",
        "-1",
        "--seeds",
        "1",
        "--distributed",
        "--coordinator",
        f"localhost:{port}",
        "--num-processes",
        "2",
        *sim,
        "--sim.train.epochs",
        "1",
        "--sim.run.dir",
        str(tmp_path),
        "--sim.run.no-progress",
    ]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = [
        subprocess.Popen(
            args + ["--process-id", str(i)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=1800) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    assert "process 0 of 2 runs 2 " in outs[0][0] and "process 1 of 2 runs 1 " in outs[1][0]
    assert "wrote" in outs[0][0] and "wrote" not in outs[1][0]  # the summary is written once
    summary = list(csv.DictReader(open(tmp_path / "summary.csv")))
    assert [r["config"] for r in summary] == ["d0-3", "d0-2", "d0-1"]
    for d0 in ("-3", "-2", "-1"):
        assert len(list(csv.DictReader(open(tmp_path / f"d0{d0}" / "seed0" / "metrics.csv")))) == 1
    assert (tmp_path / "config.json").exists() and (tmp_path / "prior.json").exists()
