"""experiments/prior_questions.py on synthetic logs (numpy + matplotlib; no jax, no env): each
question pairs the runs it names by seed, and its figure is drawn."""

from __future__ import annotations

import csv
import json
import pathlib
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import prior_questions  # noqa: E402

SEEDS, EPOCHS = 5, 8
MODEL = [f"model_error_h{h}" for h in prior_questions.HORIZONS] + ["rollout_terminated"]


def write_csv(path: pathlib.Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def rows_of(seed: int, shift: float = 0.0, error: float = 1.0, zeta: float = 0.3) -> list[dict]:
    """A run whose returns are a seed-dependent curve + `shift` (so a paired difference is exactly
    `shift` at every seed while the seeds differ among themselves)."""
    rng = np.random.default_rng(seed)
    base = 500 + 40 * seed + rng.normal(0, 30, EPOCHS)
    return [
        {
            "epoch": e + 1,
            "env_steps": 1000 * (e + 1),
            "eval_return": base[e] + shift,
            "eval_actor_return": base[e] - 100 + 2 * shift,
            "eval_prior_return": base[e] - 50,
            "zeta_bas": zeta,
            **{c: error * (1 + i) for i, c in enumerate(MODEL)},
        }
        for e in range(EPOCHS)
    ]


def test_the_variants_questions_pair_by_seed(tmp_path):
    for mode in ("tracking", "distance"):
        for seed in range(SEEDS):
            for variant, shift, error in (
                ("ipk", 0.0, 1.0),
                ("ipk_actor_rollouts", -7.0, 1.0),
                ("mbpo_matched", 0, 3.0),
            ):
                write_csv(tmp_path / mode / variant / f"seed{seed}.csv", rows_of(seed, shift, error))
    prior_questions.main(["--variants", str(tmp_path), "--sweep", str(tmp_path / "none"), "--n-boot", "200"])
    got = json.loads((tmp_path / "questions.json").read_text())
    fused = got["actor_rollouts"]["tracking"]["fused: actor_rollouts − ipk"]["auc"]
    assert fused["mean"] == pytest.approx(-7.0) and fused["low"] == pytest.approx(-7.0) and fused["ahead"] == 0
    actor = got["actor_rollouts"]["distance"]["actor alone: actor_rollouts − ipk"]["last"]
    assert actor["mean"] == pytest.approx(-14.0) and actor["n"] == SEEDS
    prior = got["actor_rollouts"]["tracking"]["actor alone − prior, ipk"]["auc"]
    assert prior["mean"] == pytest.approx(-50.0)
    h20 = got["model"]["distance"]["model_error_h20"]
    assert h20["ipk"] == pytest.approx(4.0) and h20["mbpo_matched"] == pytest.approx(12.0)
    assert all(d["mean"] == pytest.approx(8.0) and d["ahead"] == SEEDS for d in h20["by_third"][:1])
    for name in ("question_actor_rollouts", "question_model"):
        assert (tmp_path / f"{name}.png").stat().st_size > 0


def test_the_sweep_question_pairs_each_configuration_with_the_default_and_the_records_mbpo(tmp_path):
    sweep, record = tmp_path / "sweep", tmp_path / "record"
    configs = (
        ("d0-1.5", -1.5, "dual", "", 0.0),
        ("d0-3", -3.0, "dual", "", 20.0),
        ("d0-1.5_zeta0.5", -1.5, "fixed", "0.5", -5.0),
    )
    summary = []
    for name, d0, rule, zeta, shift in configs:
        for seed in range(SEEDS):
            write_csv(sweep / name / f"seed{seed}" / "metrics.csv", rows_of(seed, shift))
            summary.append({"config": name, "d0": d0, "zeta_rule": rule, "zeta": zeta, "seed": seed})
    write_csv(sweep / "summary.csv", summary)
    for seed in range(SEEDS):
        write_csv(record / "distance" / "mbpo" / f"seed{seed}.csv", rows_of(seed, -30.0))
    prior_questions.main(
        ["--variants", str(tmp_path / "none"), "--sweep", str(sweep), "--record", str(record), "--n-boot", "200"]
    )
    got = json.loads((sweep / "questions.json").read_text())
    assert got["default"] == "d0-1.5" and got["epochs"] == [1, EPOCHS]
    better = got["configs"]["d0-3"]
    assert better["d_auc"]["mean"] == pytest.approx(20.0) and better["d_auc"]["ahead"] == SEEDS
    assert better["d_actor_last"]["mean"] == pytest.approx(40.0)
    assert better["minus_mbpo_late"]["mean"] == pytest.approx(50.0)
    assert better["ahead_of_mbpo_epochs"] == list(range(EPOCHS - 4, EPOCHS + 1))
    assert got["configs"]["d0-1.5_zeta0.5"]["d_return_last"]["mean"] == pytest.approx(-5.0)
    assert (sweep / "question_d0_zeta.png").stat().st_size > 0
