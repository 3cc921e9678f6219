"""experiments/paper.py: the comparison's variants, how they group into programs, and its checks
of the command line (no program is compiled here)."""

from __future__ import annotations

import importlib.util
import pathlib

import pytest
from toy import ToyEnv

from ipk_jax.agents.registry import make_algo

ROOT = pathlib.Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("paper", ROOT / "experiments" / "paper.py")
paper = importlib.util.module_from_spec(spec)
spec.loader.exec_module(paper)
TABLE = ((0.0, 1.0), (-1.0, 0.0), (0.0, 1.0), (-1.0, 0.0))


def own(member):
    return make_algo(member.cmd, 7, 4, TABLE)


def test_the_matched_baselines_have_ipk_mbpos_learner_exactly():
    members = {(m.variant, m.mode, m.seed): m for m in paper.members_of(paper.parse(["--seeds", "0"]), 4)}
    ipk = own(members["ipk", "tracking", 0])
    for name in ("sac_matched", "mbpo_matched"):
        algo = own(members[name, "tracking", 0])
        assert algo.sac_config == ipk.sac_config, name  # G, LayerNorm, H̄, network, batch
        assert algo.sac_algo.updates_per_step == ipk.sac_algo.updates_per_step
    mbpo_matched = own(members["mbpo_matched", "tracking", 0]).knobs().variant
    assert (int(mbpo_matched.rollout_length), float(mbpo_matched.real_ratio)) == (
        ipk.mbpo.rollout_length,
        pytest.approx(ipk.mbpo.real_ratio),
    )
    # each baseline at its own best: SAC G = 1 without LayerNorm and no model rows, MBPO its shorter rollouts
    sac = own(members["sac", "tracking", 0])
    assert sac.sac_algo.updates_per_step == 1 and not sac.sac_config.critic_layer_norm
    assert float(sac.knobs().variant.real_ratio) == 1.0 and not sac.parts.model
    assert int(own(members["mbpo", "tracking", 0]).knobs().variant.rollout_length) < ipk.mbpo.rollout_length
    # both target entropies for every algorithm
    for name in ("sac", "sac_matched", "mbpo", "mbpo_matched", "ipk"):
        assert own(members[name, "distance", 0]).sac_config.target_entropy == -2.0
        assert own(members[name + "_te4", "distance", 0]).sac_config.target_entropy == -4.0


def test_the_comparison_is_one_program_with_every_variant_mode_and_seed_inside():
    members = paper.members_of(paper.parse([]), 4)
    [program] = paper.built_programs(members, ToyEnv(), TABLE)
    assert {(m.variant, m.mode, m.seed) for m in program.members} == {
        (v, mode, s)
        for v in paper.variants(4)
        if v not in paper.beside()  # run only when named
        for mode in ("tracking", "distance")
        for s in range(5)
    }
    algo = program.trainer.algo  # compiled for the largest G and k, with every part
    assert algo.parts.learner and algo.parts.model and algo.parts.prior and program.masked_updates
    assert algo.mbpo.rollout_length == 20 and algo.sac_algo.updates_per_step == 5
    # what differs is data: each member's own algorithm, G and rollouts
    by_name = {m.variant: i for i, m in reversed(list(enumerate(program.members)))}
    v, g = program.knobs.variant, program.knobs.sac.updates_per_step
    assert bool(v.basic_only[by_name["basic"]]) and int(g[by_name["basic"]]) == 0
    assert float(v.real_ratio[by_name["sac"]]) == 1.0 and int(g[by_name["sac"]]) == 1
    assert int(v.rollout_length[by_name["mbpo"]]) == 5 and int(v.rollout_length[by_name["mbpo_matched"]]) == 20
    assert bool(v.guided[by_name["ipk_zeta1"]]) and not bool(v.guided[by_name["mbpo"]])
    # and the setup records them as the run held them
    sac = paper.setup_record(program.members[by_name["sac"]], program, ToyEnv(), TABLE, [0], "cpu", "x")
    assert sac["held_as_data"]["variant"]["real_ratio"] == 1.0 and sac["held_as_data"]["sac"]["updates_per_step"] == 1
    assert sac["held_as_data"]["zeta"]["zeta_fixed"] == 0.0 and sac["held_as_data"]["zeta"]["fixed_rule"]


def test_pieces_merge_in_timing_json_and_plan_from_it(tmp_path, capsys):
    """Two pieces (seeds 0 1, then 2 3 4) make one complete record; a piece continued from its
    state adds a call; --plan prints pieces that fit from the last piece's figures."""
    path = tmp_path / "timing.json"

    def piece(seeds, epochs, wall=100.0):
        return {
            "seeds": seeds,
            "modes": ["tracking", "distance"],
            "variants": ["sac"],
            "epochs": epochs,
            "wall_s": wall,
            "startup": {"wall_s": 40.0},
            "epoch_s_mean": 4.0,
            "members": 2 * len(seeds),
            "device": "cpu",
        }

    import json

    path.write_text(json.dumps(paper.record_piece(path, piece([0, 1], [0, 3]), 30)))
    timing = paper.record_piece(path, piece([0, 1], [3, 30]), 30)  # the same piece, continued
    assert [c["epochs"] for c in timing["pieces"][0]["calls"]] == [[0, 3], [3, 30]]
    assert timing["pieces"][0]["epochs"] == [0, 30] and timing["complete"]
    path.write_text(json.dumps(timing))
    timing = paper.record_piece(path, piece([2, 3, 4], [0, 12]), 30)
    assert len(timing["pieces"]) == 2 and not timing["complete"] and timing["wall_s"] == 300.0
    path.write_text(json.dumps(timing))
    # the last piece ran 3 seeds x 2 modes at 4 s an epoch after 40 s: 5 seeds take 40 + 30 x 4 x 10/6
    paper.main(["--plan", "300", "--out", str(tmp_path)])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("# 1 piece(s) of about 240 s") and "--seeds 0 1 2 3 4" in lines[1]
    paper.main(["--plan", "150", "--out", str(tmp_path)])  # one mode at a time: 40 + 30 x 4 x 5/6
    lines = capsys.readouterr().out.splitlines()[1:]
    assert len(lines) == 2 and "--seeds 0 1 2 3 4 --modes tracking " in lines[0]
    paper.main(["--plan", "130", "--out", str(tmp_path)])  # 4 seeds a mode: 40 + 30 x 4 x 4/6
    lines = capsys.readouterr().out.splitlines()[1:]
    assert len(lines) == 4 and "--seeds 0 1 2 3 --modes tracking " in lines[0] and "--seeds 4 " in lines[2]
    assert "no piece" in one_error_line(capsys, lambda: paper.main(["--plan", "41", "--out", str(tmp_path)]))


def test_a_damaged_or_foreign_state_is_refused_before_compiling(tmp_path, capsys):
    import jax.numpy as jnp

    from ipk_jax import checkpoint

    args = paper.parse(["--variants", "sac", "--seeds", "0", "--state", str(tmp_path / "state")])
    [program] = paper.built_programs(paper.members_of(args, 4), ToyEnv(), TABLE)
    assert not paper.check_state(args, [program])  # nothing saved yet: a fresh start
    saved = tmp_path / "state" / program.name
    checkpoint.save(saved, 3, {"x": jnp.arange(4.0)}, {"epoch": 3, "setup": paper.program_setup(program)})
    assert paper.check_state(args, [program])
    checkpoint.save(saved, 4, {"x": jnp.arange(4.0)}, {"epoch": 4, "setup": [["other"]]})
    assert "another setup" in one_error_line(capsys, lambda: paper.check_state(args, [program]))
    for f in (saved / "4").rglob("*"):
        if f.is_file() and f.stat().st_size > 64:
            f.write_bytes(b"x" * f.stat().st_size)
    assert "fresh --state" in one_error_line(capsys, lambda: paper.check_state(args, [program]))
    (tmp_path / "file").write_text("")
    assert "not a directory" in one_error_line(capsys, lambda: paper.parse(["--state", str(tmp_path / "file")]))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--variants", "sac", "nope"], "unknown"),
        (["--variants", "sac", "prior"], "read from the ipk runs"),
        (["--epochs", "0"], "--epochs must be >= 1"),
        (["--set", "sac.batch_size"], "SECTION.FIELD=VALUE"),
        (["--set", "sac.batch_size=abc"], "must be JSON"),
        (["--time-limit", "-1"], "--time-limit"),
        (["--seeds", "0", "0"], "distinct seeds"),
        (["--seeds", "-1"], "distinct seeds"),
        (["--plan", "0"], "--plan"),
    ],
)
def test_bad_command_lines_stop_before_any_work(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        paper.parse(argv + ["--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and message in err and err.count("\n") == 1 and err.startswith("error: "), err
    assert not (tmp_path / "out").exists()


def one_error_line(capsys, call) -> str:
    """The one `error:` line (status 2) a call stops with."""
    with pytest.raises(SystemExit) as exc:
        call()
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.count("\n") == 1 and err.startswith("error: "), err
    return err


@pytest.mark.parametrize("setting, field", [("sac.batch_size=100000", "replay_capacity"), ("sac.gamma=2.0", "gamma")])
def test_a_bad_setting_names_the_variant_and_the_field(setting, field, capsys):
    args = paper.parse(["--set", setting])
    assert field in one_error_line(capsys, lambda: paper.members_of(args, 4))


@pytest.mark.slow
def test_the_comparison_stops_saves_and_continues_as_one_run(tmp_path):
    """On the toy env: a run stopped by --time-limit after epoch 1 and continued from --state
    writes the rows an uninterrupted run writes, bit for bit; `prior` holds the ipk runs'
    eval_prior_* columns; timing.json records both parts."""
    import time

    from ipk_jax.records import read_csv_rows

    small = [
        "--epochs",
        "2",
        "--steps",
        "60",
        "--seeds",
        "0",
        "1",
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

            def rows(run):  # NaN (SAC's ζ and model figures) as text, so that equal rows compare equal
                return [
                    {k: "nan" if v != v else v for k, v in r.items() if k not in drop}
                    for r in read_csv_rows(tmp_path / run / "distance" / variant / f"seed{seed}.csv")
                ]

            assert rows("whole") == rows("parts"), (variant, seed)
            assert whole.count("\n") == 3  # header and two epochs
    ipk = read_csv_rows(tmp_path / "whole" / "distance" / "ipk" / "seed0.csv")
    prior = read_csv_rows(tmp_path / "whole" / "distance" / "prior" / "seed0.csv")
    assert [r["eval_return"] for r in prior] == [r["eval_prior_return"] for r in ipk]
    assert [r["eval_completion_rate"] for r in prior] == [r["eval_prior_completion_rate"] for r in ipk]
    import json

    timing = json.loads((tmp_path / "parts" / "timing.json").read_text())
    assert timing["complete"] and [c["epochs"] for c in timing["pieces"][0]["calls"]] == [[0, 1], [1, 2]]
    setup = json.loads((tmp_path / "whole" / "distance" / "setup-ipk.json").read_text())
    assert setup["algorithm"]["sac_config"]["target_entropy"] == -2.0 and setup["commit"]


@pytest.mark.slow  # two processes compile the simulator's comparison program (minutes on 2 cores)
def test_two_processes_each_run_their_share_and_process_zero_writes_the_record(tmp_path):
    """paper.py --distributed over two CPU processes (as ipk_jax.sweep's two-process test runs): each
    runs its share of the runs (whole seeds), every run's CSV is written, process 0 alone writes
    timing.json and the report once both have finished."""
    import json
    import os
    import socket
    import subprocess
    import sys

    from ipk_jax.records import read_csv_rows

    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    out = tmp_path / "out"
    args = [sys.executable, str(ROOT / "experiments" / "paper.py"), "--out", str(out), "--epochs", "1"]
    args += ["--steps", "16", "--seeds", "0", "1", "--modes", "tracking", "--eval-episodes", "1"]
    args += ["--variants", "basic", "sac", "ipk", "prior", "--distributed", "--coordinator", f"localhost:{port}"]
    args += ["--num-processes", "2", "--set", "sac_algo.initial_exploration=8", "sac_algo.learning_starts=8"]
    args += ["sac.batch_size=8", "sac.hidden=[16,16]", "ensemble.hidden=[8]", "ensemble.batch_size=8"]
    args += ["ensemble.max_epochs=2", "mbpo.model_train_freq=8", "mbpo.rollout_batch=8", "env.task_length=20"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = [
        subprocess.Popen(
            args + ["--process-id", str(i)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=1800) for p in procs]
    for p, (stdout, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    # 6 runs ordered by seed: seed 0's three in process 0, seed 1's in process 1
    assert "3 runs in 1 program(s)" in outs[0][0] and "comparison_p0: 3 runs" in outs[0][0]
    assert "comparison_p1: 3 runs" in outs[1][0]
    for variant in ("basic", "sac", "ipk", "prior"):
        for seed in (0, 1):
            assert len(read_csv_rows(out / "tracking" / variant / f"seed{seed}.csv")) == 1, (variant, seed)
    timing = json.loads((out / "timing.json").read_text())
    assert timing["complete"] and timing["pieces"][0]["processes"] == 2
    assert (out / "headline.md").is_file()
    assert json.loads((out / "tracking" / "setup-ipk.json").read_text())["seeds"] == [0, 1]
