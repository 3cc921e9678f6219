"""experiments/report.py: paired differences, IQM, the common-epoch rule, the files it writes. Synthetic
logs only (numpy + matplotlib; no jax, no env)."""

from __future__ import annotations

import importlib.util
import json
import math
import pathlib
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("paper_report", ROOT / "experiments" / "report.py")
report = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = report  # dataclasses look their module up
_spec.loader.exec_module(report)

SEEDS, EPOCHS, EPISODES = 5, 6, 4
N_BOOT = 2000
FIGURES = ("return_vs_baselines", "completion_rate", "waypoints", "actor_alone", "q_vs_mc", "paired_diff")


def episodes_of(variant: str, seed: int, epoch: int, mode: str) -> np.ndarray:
    """Known structure: ipk's episodes = sac's + 10 exactly, sac_matched's = sac's − 3; the ipk actor
    alone = prior + 5 exactly. Every other value is seeded noise, different per seed and epoch."""
    base = 100 if mode == "tracking" else 300
    rng = np.random.default_rng([seed, epoch, base])
    sac = base + 7.0 * epoch + rng.normal(0, 20, EPISODES)
    prior = base + 30 + np.random.default_rng([seed, epoch, base, 1]).normal(0, 15, EPISODES)
    basic = base - 20 + np.random.default_rng([seed, epoch, base, 2]).normal(0, 5, EPISODES)
    return {
        "sac": sac,
        "ipk": sac + 10.0,
        "sac_matched": sac - 3.0,
        "prior": prior,
        "basic": basic,
        "ipk.actor": prior + 5.0,
    }[variant]


def write_dataset(root: pathlib.Path, modes=("tracking", "distance"), epochs=None, drop=()) -> pathlib.Path:
    """<root>/<mode>/<variant>/seed<k>.csv; `epochs`: {(mode, variant): last epoch} to cut runs short,
    `drop`: {(variant, column)} left out of the header."""
    epochs = epochs or {}
    for mode in modes:
        for variant in ("basic", "prior", "sac", "sac_matched", "ipk"):
            folder = root / mode / variant
            folder.mkdir(parents=True)
            for seed in range(SEEDS):
                rows = []
                for epoch in range(1, epochs.get((mode, variant), EPOCHS) + 1):
                    ep = episodes_of(variant, seed, epoch, mode)
                    row = {
                        "epoch": epoch,
                        "env_steps": 1000 * epoch,
                        "train_return": "" if epoch == 1 else 50.0,
                        "eval_return": ep.mean(),
                        "eval_completion_rate": 0.25 * (seed % 5),
                        "eval_lost_rate": 0.0,
                        "eval_timeout_rate": 0.0,
                        "eval_waypoints": 3.0 + seed,
                        "eval_episode_returns": " ".join(f"{v:.17g}" for v in ep),
                    }
                    if variant not in ("basic", "prior"):
                        row["eval_q0"] = 10.0 ** (epoch if variant == "sac" else 1)
                        row["eval_mc_return0"] = 40.0 + seed
                    if variant == "ipk":
                        actor = episodes_of("ipk.actor", seed, epoch, mode)
                        prior = episodes_of("prior", seed, epoch, mode)
                        row.update(
                            {
                                "eval_actor_return": actor.mean(),
                                "eval_actor_completion_rate": 0.5,
                                "eval_actor_waypoints": 2.0,
                                "eval_actor_episode_returns": " ".join(f"{v:.17g}" for v in actor),
                                "eval_prior_return": prior.mean(),
                                "eval_prior_episode_returns": " ".join(f"{v:.17g}" for v in prior),
                                "kl": 1.0,
                                "zeta_bas": 0.5,
                            }
                        )
                    rows.append({k: v for k, v in row.items() if (variant, k) not in drop})
                header = list(rows[0])
                lines = [",".join(header)] + [",".join(str(r[k]) for k in header) for r in rows]
                (folder / f"seed{seed}.csv").write_text("\n".join(lines) + "\n")
    return root


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    out = write_dataset(tmp_path_factory.mktemp("paper"))
    report.write_report(out, n_boot=N_BOOT)
    return out, json.loads((out / "paper_summary.json").read_text())


def test_paired_difference_and_its_bootstrap():
    rng = np.random.default_rng(0)
    b = rng.normal(0, 30, size=(5, 8))
    shift = np.array([9.0, 10.5, 10.0, 11.0, 9.5])[:, None]
    got = report.paired_difference(b + shift, b, np.random.default_rng(1), n_boot=5000)
    assert got["mean"] == pytest.approx(10.0) and got["ahead"] == 5 and got["n"] == 5
    assert 9.0 <= got["low"] < 10.0 < got["high"] <= 11.0
    again = report.paired_difference(b + shift, b, np.random.default_rng(1), n_boot=5000)
    assert again == got  # every draw from the generator passed in
    # a window of epochs, and a difference that splits the seeds
    mixed = b + np.array([5.0, -1.0, 2.0, -3.0, 4.0])[:, None]
    got = report.paired_difference(mixed, b, np.random.default_rng(2), epochs=slice(-2, None))
    assert got["ahead"] == 3 and got["mean"] == pytest.approx(1.4) and got["low"] < 0 < got["high"]
    with pytest.raises(ValueError, match="seeds, epochs"):
        report.paired_difference(b, b[:, :3], np.random.default_rng(0))


def test_iqm_by_hand():
    assert report.iqm([3.0, 1.0, 2.0, 4.0]) == pytest.approx(2.5)  # the middle two of four
    assert report.iqm(np.arange(1, 9)) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    # five values: 1.25 dropped at either end, the boundary values weighted 0.75
    assert report.iqm([100.0, 0.0, 10.0, 2.0, 1.0]) == pytest.approx((0.75 * 1 + 2 + 0.75 * 10) / 2.5)
    assert report.iqm([7.0, math.nan]) == 7.0
    got = report.iqm_ci([np.array([1.0, 2, 3, 4])] * 3, np.random.default_rng(0), n_boot=200)
    assert got["iqm"] == pytest.approx(2.5) and got["low"] == got["high"] == pytest.approx(2.5)


def test_mean_band_is_seeded_and_brackets_the_mean():
    vals = np.random.default_rng(3).normal(size=(6, 4)) + np.arange(4)
    mean, low, high = report.mean_band(vals, np.random.default_rng(0), n_boot=2000)
    np.testing.assert_allclose(mean, vals.mean(0))
    assert np.all(low < mean) and np.all(mean < high)
    assert all(
        np.array_equal(x, y)
        for x, y in zip((mean, low, high), report.mean_band(vals, np.random.default_rng(0), n_boot=2000))
    )


def test_report_numbers(full):
    out, summary = full
    assert set(summary) == {"tracking", "distance"}
    for mode, s in summary.items():
        assert s["common_epochs"] == [1, EPOCHS] and s["window"] == [EPOCHS - 1, EPOCHS]  # last third of 6
        d = s["paired"]["ipk - sac"]["window"]
        assert d["mean"] == pytest.approx(10.0) and d["low"] <= 10.0 + 1e-9 and d["high"] >= 10.0 - 1e-9
        assert d["high"] - d["low"] < 1e-6 and d["ahead"] == 5 and d["n"] == 5
        assert s["paired"]["ipk - sac_matched"]["window"]["mean"] == pytest.approx(13.0)
        assert {"ipk - prior", "ipk - basic"} <= set(s["paired"])
        # the actor alone = prior + 5 at every epoch
        actor = s["actor_alone"]["ipk.actor - prior"]
        assert set(actor["by_epoch"]) == {str(e) for e in range(1, EPOCHS + 1)}
        assert all(r["mean"] == pytest.approx(5.0) and r["ahead"] == 5 for r in actor["by_epoch"].values())
        # IQM of the pooled 5 seeds × 2 epochs × 4 episodes (40 values: the middle 20 exactly)
        pooled = np.sort(
            np.concatenate([episodes_of("sac", k, e, mode) for k in range(SEEDS) for e in (EPOCHS - 1, EPOCHS)])
        )
        iq = s["headline"]["sac"]["iqm_window"]
        assert iq["iqm"] == pytest.approx(pooled[10:30].mean()) and iq["low"] <= iq["iqm"] <= iq["high"]
        assert iq["episodes"] == 40
        assert s["headline"]["ipk"]["iqm_window"]["iqm"] == pytest.approx(pooled[10:30].mean() + 10.0)
        assert s["headline"]["sac"]["completion_rate_window"] == pytest.approx(0.5)  # mean of 0, .25, ..., 1
        assert s["per_epoch"]["ipk"]["mean"] == pytest.approx(s["per_epoch"]["sac"]["mean"] + 10.0)

    tables = (out / "paper_tables.md").read_text()
    assert "better = higher return / higher completion rate / more waypoints" in tables
    assert "## Mode I (tracking)" in tables and "## Mode II (distance)" in tables
    assert "+10.0 [+10.0, +10.0]" in tables and "5 of 5" in tables
    assert "the actor alone is ahead of the prior as executed in 5 of 5 seeds" in tables


def test_figures_and_captions(full):
    from PIL import Image

    out, _ = full
    for mode in ("tracking", "distance"):
        for name in FIGURES:
            png, pdf = out / f"{mode}_{name}.png", out / f"{mode}_{name}.pdf"
            assert pdf.read_bytes()[:4] == b"%PDF", pdf
            with Image.open(png) as im:
                assert round(im.info["dpi"][0]) == 200
        assert not (out / f"{mode}_return_te4.png").exists()  # no −4 variant in this dataset
        assert not (out / f"{mode}_ablations.png").exists()  # nor any ablation
    captions = (out / "figures.md").read_text()
    assert "tracking_return_vs_baselines" in captions and "n = 5 seeds" in captions and "bootstrap 95%" in captions


def test_only_the_common_epochs_count(tmp_path):
    out = write_dataset(tmp_path, modes=("tracking",), epochs={("tracking", "sac"): 4})
    # make ipk's epochs past the common range absurd: any statistic using them would show it
    for seed in range(SEEDS):
        path = out / "tracking" / "ipk" / f"seed{seed}.csv"
        lines = path.read_text().splitlines()
        header = lines[0].split(",")
        col = header.index("eval_return")
        for i in (5, 6):
            cells = lines[i].split(",")
            cells[col] = "1e6"
            lines[i] = ",".join(cells)
        path.write_text("\n".join(lines) + "\n")
    report.write_report(out, n_boot=500, figures=False)
    s = json.loads((out / "paper_summary.json").read_text())["tracking"]
    assert s["common_epochs"] == [1, 4] and s["window"] == [3, 4] and s["beyond_common_range"]["ipk"] == EPOCHS
    assert s["paired"]["ipk - sac"]["window"]["mean"] == pytest.approx(10.0)
    assert s["paired"]["ipk - sac"]["all_epochs"]["mean"] == pytest.approx(10.0)
    expect = np.mean([episodes_of("ipk", k, e, "tracking").mean() for k in range(SEEDS) for e in range(1, 5)])
    assert s["headline"]["ipk"]["return_all"]["mean"] == pytest.approx(expect)
    assert set(s["per_epoch"]["ipk"]["by_epoch"]) == {"1", "2", "3", "4"}
    tables = (out / "paper_tables.md").read_text()
    assert "common epochs 1–4" in tables and "`sac` logged fewer epochs; the other 4 variants ran to epoch 6" in tables
    assert "\n| 4 | " in tables and "\n| 5 | " not in tables  # no epoch-5 row in the per-epoch tables
    assert s["per_epoch"]["ipk"]["mean"] < 1000 and s["headline"]["ipk"]["return_window"]["high"] < 1000


def test_missing_columns_are_skipped(tmp_path):
    drop = {
        ("sac", "eval_episode_returns"),
        ("sac", "eval_completion_rate"),
        ("sac", "eval_q0"),
        ("ipk", "eval_actor_completion_rate"),
        ("sac_matched", "env_steps"),
    }
    out = write_dataset(tmp_path, modes=("distance",), drop=drop)
    report.write_report(out, n_boot=300)
    s = json.loads((out / "paper_summary.json").read_text())["distance"]
    assert s["headline"]["sac"]["iqm_window"] is None and s["headline"]["sac"]["completion_rate_window"] is None
    assert s["paired"]["ipk - sac"]["window"]["mean"] == pytest.approx(10.0)
    assert (out / "distance_q_vs_mc.png").exists() and (out / "distance_completion_rate.png").exists()
    assert not (out / "tracking_return_vs_baselines.png").exists()


def test_cli_without_logs_fails_in_one_line(tmp_path, capsys):
    (tmp_path / "tracking" / "sac").mkdir(parents=True)
    with pytest.raises(SystemExit) as stop:
        report.main(["--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1 and "seed<k>.csv" in err and str(tmp_path) in err
