"""The Python API: `import ipk_jax` is cheap, `ipk_jax.load` restores a run's policy exactly, bad
input is refused before anything is written, and the README's snippet runs."""

from __future__ import annotations

import pathlib
import re
import subprocess
import sys

import jax
import numpy as np
import pytest

import ipk_jax

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"
TINY_GYM = {"env": "Pendulum-v1", "sac.hidden": (16, 16), "sac.batch_size": 16, "sac_algo.replay_capacity": 64}


def test_import_is_cheap_and_the_cli_module_stays_a_module():
    code = (
        "import sys, ipk_jax; assert 'jax' not in sys.modules and 'ipk_jax.api' not in sys.modules, "
        "sorted(m for m in sys.modules if m.startswith(('jax', 'ipk_jax')))"
    )
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).returncode == 0
    from ipk_jax.train import main

    assert callable(ipk_jax.train) and ipk_jax.train.main is main  # the module, callable as the API's train


def gym_run(tmp_path, seed=3) -> tuple[pathlib.Path, object]:
    """A gym run directory as `train gym` writes one, its checkpoint a fresh host state (no training)."""
    from ipk_jax import api, checkpoint
    from ipk_jax.agents.registry import make_algo, resolve
    from ipk_jax.loops.host import init_state
    from ipk_jax.rundir import RunDir

    cmd = resolve(api.command("gym", {**TINY_GYM, "run.seed": seed}))
    run = RunDir(tmp_path / "gym")
    run.write_json("config.json", cmd)
    state = init_state(make_algo(cmd, 3, 1), jax.random.key(seed))
    checkpoint.save(run.path / "checkpoints", 1, state, {"epoch": 1, "env_steps": 10})
    return run.path, state


def test_load_restores_the_checkpointed_policy_single_and_batched(tmp_path):
    path, state = gym_run(tmp_path)
    policy = ipk_jax.load(path)
    assert policy.epoch == 1 and policy.config.env == "Pendulum-v1" and policy.config.sac.hidden == (16, 16)
    obs = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, -2.0], [-1.0, 0.0, 8.0]], np.float32)
    want = np.asarray(policy.algo.eval_act(state.agent, obs, jax.random.key(0)))
    batch = policy(obs)
    assert isinstance(batch, np.ndarray) and batch.shape == (3, 1)
    np.testing.assert_allclose(batch, 2.0 * want, rtol=1e-6)  # Pendulum's Box is [-2, 2]
    np.testing.assert_allclose(policy(obs[1]), batch[1], rtol=1e-6)
    with pytest.raises(ValueError, match=r"obs must have shape \(3,\)"):
        policy(np.zeros(7))
    # what a policy cannot act on is refused, not turned into NaN actions or cast silently
    for bad in (np.array([1.0, np.nan, 0.0]), np.array([[1.0, 0.0, np.inf]]), np.array([1e39, 0.0, 0.0])):
        with pytest.raises(ValueError, match="non-finite"):
            policy(bad)
    for bad in (np.array([1, 0, 1], bool), np.array([1j, 0, 0]), np.array(["1", "0", "0"])):
        with pytest.raises(ValueError, match="real numbers"):
            policy(bad)
    np.testing.assert_allclose(policy(np.array([1, 0, 2])), policy(np.array([1.0, 0.0, 2.0])))  # integers are numbers


def test_act_jax_gives_nan_actions_for_rows_it_cannot_act_on(tmp_path):
    """The jitted path cannot refuse (it may run inside the caller's jit): a row holding a NaN or an
    infinity gets NaN for every action value, never a plausible action (the basic controller's
    rules gave 0 on some motors), the other rows unchanged; the SAC network's as well."""
    import jax.numpy as jnp

    from ipk_jax.commands import SimCommand
    from ipk_jax.rundir import RunDir

    basic = RunDir(tmp_path / "basic")  # a basic run's record: its config and prior, no checkpoint
    basic.write_json("config.json", SimCommand(algo="basic"))
    basic.write_json("prior.json", {"table": [[0.0, 1.0], [-1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]})
    key = jax.random.key(0)
    for policy in (ipk_jax.load(basic.path), ipk_jax.load(gym_run(tmp_path)[0])):
        good = np.linspace(-1.0, 1.0, policy.obs_size)
        rows = [np.full(policy.obs_size, np.nan), np.r_[np.inf, good[1:]], np.r_[good[:-1], -np.inf], good]
        obs = jnp.asarray(np.array(rows), jnp.float32)
        for act in (policy.act_jax, jax.jit(policy.act_jax)):  # alone, and inside a caller's jit
            action = np.asarray(act(obs, key))
            assert np.isnan(action[:3]).all() and np.isfinite(action[3]).all(), action
            np.testing.assert_allclose(action[3], np.asarray(act(obs.at[:3].set(0.5), key))[3], rtol=1e-6)


def test_load_and_train_refuse_bad_input_naming_it(tmp_path):
    path, _ = gym_run(tmp_path)
    with pytest.raises(ValueError, match="policy must be one of.*fused.*actor"):
        ipk_jax.load(path, policy="mean")
    with pytest.raises(ValueError, match="actor.*`sac` run"):
        ipk_jax.load(path, policy="actor")
    with pytest.raises(ValueError, match="not a run directory"):
        ipk_jax.load(tmp_path / "nothing")
    before = sorted(tmp_path.rglob("*"))
    with pytest.raises(ValueError, match=r"unknown setting.*train\.epoch\b"):
        ipk_jax.train("gym", {"train.epoch": 1, "run.root": str(tmp_path)})
    with pytest.raises(ValueError, match="train.epochs must be >= 1"):
        ipk_jax.train("gym", {"train.epochs": 0, "run.root": str(tmp_path)})
    with pytest.raises(ValueError, match="command must be one of"):
        ipk_jax.train("simulator")
    with pytest.raises(ValueError, match="not a registered gymnasium id"):  # a ValueError, not an exit
        ipk_jax.train("gym", {"env": "NoSuchEnv-v9", "run.root": str(tmp_path)})
    assert sorted(tmp_path.rglob("*")) == before  # nothing written
    with pytest.raises(ValueError, match=r"is not empty \(checkpoints"):  # found once the command is checked
        ipk_jax.train("gym", {**TINY_GYM, "run.dir": str(path)})


def readme_snippet() -> str:
    """The first Python block of the README's opening (before its first section)."""
    opening = README.read_text().split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", opening, re.S)
    assert blocks, "no Python snippet in the README's opening"
    return blocks[0]


def test_the_readme_snippet_is_short_and_uses_the_api():
    code = readme_snippet()
    assert len(code.strip().splitlines()) <= 5
    assert "ipk_jax.train(" in code and "ipk_jax.load(" in code


@pytest.mark.slow  # trains 400 Pendulum steps with SAC (about 30 s on 2 cores, compiling included)
def test_the_readme_snippet_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    scope = {}
    exec(compile(readme_snippet(), "README.md", "exec"), scope)
    run_dir = pathlib.Path(scope["run_dir"])
    assert (tmp_path / run_dir / "checkpoints").is_dir() and (tmp_path / run_dir / "metrics.csv").is_file()
    assert scope["policy"].epoch == 1
    assert "(8, 1)" in capsys.readouterr().out
