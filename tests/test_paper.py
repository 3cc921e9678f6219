"""experiments/paper.py: the comparison's variants, how they group into programs, and its checks
of the command line (no program is compiled here)."""

from __future__ import annotations

import importlib.util
import pathlib

import pytest

from ipk_jax import family
from ipk_jax.agents.registry import make_algo

ROOT = pathlib.Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("paper", ROOT / "experiments" / "paper.py")
paper = importlib.util.module_from_spec(spec)
spec.loader.exec_module(paper)
TABLE = ((0.0, 1.0), (-1.0, 0.0), (0.0, 1.0), (-1.0, 0.0))


def own(member):
    return make_algo(member.cmd, 7, 4, TABLE)


def test_the_matched_baselines_have_ipk_mbpos_learner_exactly():
    members = {(m.variant, m.mode, m.seed): m for m in paper.members_of(paper.parse(["--seeds", "1"]), 4)}
    ipk = own(members["ipk", "tracking", 0])
    for name in ("sac_matched", "mbpo_matched"):
        algo = own(members[name, "tracking", 0])
        sac_algo = algo.config if name == "sac_matched" else algo.sac_algo
        assert algo.sac_config == ipk.sac_config, name  # G, LayerNorm, H̄, network, batch
        assert sac_algo.updates_per_step == ipk.sac_algo.updates_per_step
    mbpo_matched = own(members["mbpo_matched", "tracking", 0])
    assert (mbpo_matched.config.rollout_length, mbpo_matched.config.real_ratio) == (
        ipk.mbpo.rollout_length,
        ipk.mbpo.real_ratio,
    )
    # each baseline at its own best: SAC G = 1 without LayerNorm, MBPO its shorter rollouts
    sac = own(members["sac", "tracking", 0])
    assert sac.config.updates_per_step == 1 and not sac.sac_config.critic_layer_norm
    assert own(members["mbpo", "tracking", 0]).config.rollout_length < ipk.mbpo.rollout_length
    # both target entropies for every algorithm
    for name in ("sac", "sac_matched", "mbpo", "mbpo_matched", "ipk"):
        assert own(members[name, "distance", 0]).sac_config.target_entropy == -2.0
        assert own(members[name + "_te4", "distance", 0]).sac_config.target_entropy == -4.0


def test_the_comparison_is_five_programs_with_every_mode_and_seed_inside():
    members = paper.members_of(paper.parse([]), 4)
    groups = family.group(members)
    variants = [sorted({m.variant for m in g}) for g in groups]
    assert variants == [
        ["basic"],
        ["sac", "sac_matched", "sac_matched_te4", "sac_te4"],
        ["mbpo", "mbpo_te4"],
        ["mbpo_matched", "mbpo_matched_te4"],
        ["ipk", "ipk_stored", "ipk_te4", "ipk_zeta1"],
    ]
    for g in groups:  # both modes and all five seeds of each variant in its program
        assert {(m.mode, m.seed) for m in g} == {(mode, s) for mode in ("tracking", "distance") for s in range(5)}


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--variants", "sac", "nope"], "unknown"),
        (["--variants", "sac", "prior"], "read from the ipk runs"),
        (["--epochs", "0"], "--epochs must be >= 1"),
        (["--set", "sac.batch_size"], "SECTION.FIELD=VALUE"),
        (["--set", "sac.batch_size=abc"], "must be JSON"),
        (["--time-limit", "-1"], "--time-limit"),
    ],
)
def test_bad_command_lines_stop_before_any_work(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        paper.parse(argv + ["--out", str(tmp_path / "out")])
    assert exc.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_bad_setting_names_the_variant_and_the_field():
    args = paper.parse(["--set", "sac.batch_size=100000"])
    with pytest.raises(SystemExit, match="replay_capacity"):
        paper.members_of(args, 4)


@pytest.mark.slow
def test_the_comparison_stops_saves_and_continues_as_one_run(tmp_path):
    """On the toy env: a run stopped by --time-limit after epoch 1 and continued from --state
    writes the rows an uninterrupted run writes, bit for bit; `prior` holds the ipk runs'
    eval_prior_* columns; timing.json records both parts."""
    import time

    from toy import ToyEnv

    from ipk_jax.records import read_csv_rows

    small = [
        "--epochs",
        "2",
        "--steps",
        "60",
        "--seeds",
        "2",
        "--eval-episodes",
        "2",
        "--modes",
        "distance",
        "--variants",
        "sac",
        "ipk",
        "prior",
        "--set",
        "sac_algo.initial_exploration=30",
        "sac_algo.learning_starts=30",
        "sac.batch_size=16",
        "sac.hidden=[16,16]",
        "mbpo.rollout_batch=8",
        "mbpo.model_train_freq=30",
        "ensemble.max_epochs=1",
        "ensemble.hidden=[8]",
        "ensemble.batch_size=8",
    ]

    def go(out, *extra):
        args = paper.parse(small + ["--out", str(out), *extra])
        members = paper.members_of(args, 4)
        return paper.run(args, members, ToyEnv(), TABLE, time.perf_counter())

    assert go(tmp_path / "whole")
    state = ["--state", str(tmp_path / "state")]
    assert not go(tmp_path / "parts", *state, "--time-limit", "1e-6")  # stops after epoch 1
    assert len(read_csv_rows(tmp_path / "parts" / "distance" / "ipk" / "seed0.csv")) == 1
    assert go(tmp_path / "parts", *state)
    for variant in ("sac", "ipk", "prior"):
        for seed in (0, 1):
            whole = (tmp_path / "whole" / "distance" / variant / f"seed{seed}.csv").read_text()
            drop = ("steps_per_s", "epoch_seconds")
            assert [
                {k: v for k, v in r.items() if k not in drop}
                for r in read_csv_rows(tmp_path / "whole" / "distance" / variant / f"seed{seed}.csv")
            ] == [
                {k: v for k, v in r.items() if k not in drop}
                for r in read_csv_rows(tmp_path / "parts" / "distance" / variant / f"seed{seed}.csv")
            ], (variant, seed)
            assert whole.count("\n") == 3  # header and two epochs
    ipk = read_csv_rows(tmp_path / "whole" / "distance" / "ipk" / "seed0.csv")
    prior = read_csv_rows(tmp_path / "whole" / "distance" / "prior" / "seed0.csv")
    assert [r["eval_return"] for r in prior] == [r["eval_prior_return"] for r in ipk]
    assert [r["eval_completion_rate"] for r in prior] == [r["eval_prior_completion_rate"] for r in ipk]
    import json

    timing = json.loads((tmp_path / "parts" / "timing.json").read_text())
    assert timing["complete"] and [r["epochs"] for r in timing["runs"]] == [[0, 1], [1, 2]]
    setup = json.loads((tmp_path / "whole" / "distance" / "setup-ipk.json").read_text())
    assert setup["algorithm"]["sac_config"]["target_entropy"] == -2.0 and setup["commit"]
