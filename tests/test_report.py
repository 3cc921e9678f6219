"""experiments/report.py and its parts (experiments/paper_report/): paired differences, IQM, the
common-epoch rule, the files it writes, on synthetic logs (numpy + matplotlib; no jax, no env); and
the record's own report redrawn from its CSVs, byte for byte."""

from __future__ import annotations

import json
import math
import pathlib
import shutil
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
RECORD = ROOT / "experiments" / "results" / "paper"
sys.path.insert(0, str(ROOT / "experiments"))  # as experiments/paper.py imports it

import report  # noqa: E402
from paper_report import statistics  # noqa: E402

SEEDS, EPOCHS, EPISODES = 5, 6, 4
N_BOOT = 2000
FIGURES = (
    "return_vs_baselines",
    "lead",
    "completion_rate",
    "waypoints",
    "actor_alone",
    "zeta_bas",
    "kl",
    "q_vs_mc",
    "paired_diff",
)
BASE = ("basic", "prior", "sac", "sac_matched", "ipk")
# every variant of experiments/paper.py, PILCO (3 seeds) and the ablations: `episodes_of` below
FULL = BASE + ("sac_te4", "mbpo", "mbpo_matched", "pilco", "ipk_te4", "ipk_zeta1", "ipk_stored")
PILCO_SEEDS = 3


def episodes_of(variant: str, seed: int, epoch: int, mode: str) -> np.ndarray:
    """Known structure: ipk's episodes = sac's + 10 exactly, sac_matched's = sac's − 3; the ipk actor
    alone = prior + 5 exactly; mbpo = ipk + 5 (IPK-MBPO never ahead); mbpo_matched = ipk − 10 up to
    epoch 3 and = ipk after (IPK-MBPO's lead ends at epoch 4); the H̄=−4 pair: ipk_te4 = sac_te4 +
    20; PILCO far below. Every other value is seeded noise, different per seed and epoch."""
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
        "mbpo": sac + 15.0,
        "mbpo_matched": sac + (0.0 if epoch <= 3 else 10.0),
        "sac_te4": sac + 1.0,
        "ipk_te4": sac + 21.0,
        "pilco": basic - 50.0,
        "ipk_zeta1": sac + 2.0,
        "ipk_stored": sac + 8.0,
    }[variant]


def write_dataset(
    root: pathlib.Path, modes=("tracking", "distance"), epochs=None, drop=(), variants=BASE
) -> pathlib.Path:
    """<root>/<mode>/<variant>/seed<k>.csv; `epochs`: {(mode, variant): last epoch} to cut runs short,
    `drop`: {(variant, column)} left out of the header. PILCO runs PILCO_SEEDS seeds, which its
    setup-pilco.json names."""
    epochs = epochs or {}
    for mode in modes:
        for variant in variants:
            folder = root / mode / variant
            folder.mkdir(parents=True)
            seeds = PILCO_SEEDS if variant == "pilco" else SEEDS
            if variant == "pilco":
                (root / mode / "setup-pilco.json").write_text(json.dumps({"seeds": list(range(seeds))}))
            for seed in range(seeds):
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
                    if variant.startswith("ipk"):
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
                                "kl": 1.0 + epoch,
                                "zeta_bas": 1.0 / epoch,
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
    got = statistics.paired_difference(b + shift, b, np.random.default_rng(1), n_boot=5000)
    assert got["mean"] == pytest.approx(10.0) and got["ahead"] == 5 and got["n"] == 5
    assert 9.0 <= got["low"] < 10.0 < got["high"] <= 11.0
    again = statistics.paired_difference(b + shift, b, np.random.default_rng(1), n_boot=5000)
    assert again == got  # every draw from the generator passed in
    # a window of epochs, and a difference that splits the seeds
    mixed = b + np.array([5.0, -1.0, 2.0, -3.0, 4.0])[:, None]
    got = statistics.paired_difference(mixed, b, np.random.default_rng(2), epochs=slice(-2, None))
    assert got["ahead"] == 3 and got["mean"] == pytest.approx(1.4) and got["low"] < 0 < got["high"]
    with pytest.raises(ValueError, match="seeds, epochs"):
        statistics.paired_difference(b, b[:, :3], np.random.default_rng(0))


def test_iqm_by_hand():
    assert statistics.iqm([3.0, 1.0, 2.0, 4.0]) == pytest.approx(2.5)  # the middle two of four
    assert statistics.iqm(np.arange(1, 9)) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    # five values: 1.25 dropped at either end, the boundary values weighted 0.75
    assert statistics.iqm([100.0, 0.0, 10.0, 2.0, 1.0]) == pytest.approx((0.75 * 1 + 2 + 0.75 * 10) / 2.5)
    assert statistics.iqm([7.0, math.nan]) == 7.0
    got = statistics.iqm_ci([np.array([1.0, 2, 3, 4])] * 3, np.random.default_rng(0), n_boot=200)
    assert got["iqm"] == pytest.approx(2.5) and got["low"] == got["high"] == pytest.approx(2.5)


def test_mean_band_is_seeded_and_brackets_the_mean():
    vals = np.random.default_rng(3).normal(size=(6, 4)) + np.arange(4)
    mean, low, high = statistics.mean_band(vals, np.random.default_rng(0), n_boot=2000)
    np.testing.assert_allclose(mean, vals.mean(0))
    assert np.all(low < mean) and np.all(mean < high)
    assert all(
        np.array_equal(x, y)
        for x, y in zip((mean, low, high), statistics.mean_band(vals, np.random.default_rng(0), n_boot=2000))
    )


def test_settles_by_hand():
    assert statistics.settles([1, 2, 3, 4], [True, False, True, True]) == 3
    assert statistics.settles([1, 2, 3], [True, True, False]) is None
    assert statistics.settles([4, 7], [True, True]) == 4 and statistics.settles([], []) is None


@pytest.fixture(scope="module")
def everything(tmp_path_factory):
    out = write_dataset(tmp_path_factory.mktemp("every"), modes=("tracking",), variants=FULL)
    report.write_report(out, n_boot=N_BOOT, figures=False)
    return out, json.loads((out / "paper_summary.json").read_text())["tracking"]


def test_leads_sample_efficiency_and_the_answer(everything):
    out, s = everything
    lead = s["paired"]["ipk - mbpo_matched"]["lead"]
    assert lead["ahead_epochs"] == [1, 2, 3] and lead["ends"] == 4 and not lead["never_ahead"]
    mbpo = s["paired"]["ipk - mbpo"]["lead"]
    assert mbpo["never_ahead"] and mbpo["ends"] is None and mbpo["behind_from"] == 1
    assert s["paired"]["ipk - sac"]["lead"]["ends"] is None and s["paired"]["ipk - sac"]["lead"]["ahead_from"] == 1
    # AUC (the mean over all epochs) and the last 5: ipk − mbpo_matched is 10 up to epoch 3, 0 after
    assert s["paired"]["ipk - mbpo_matched"]["all_epochs"]["mean"] == pytest.approx(5.0)
    assert s["paired"]["ipk - mbpo_matched"]["window"]["mean"] == pytest.approx(4.0)  # epochs 2–6
    # the −4 side: ipk_te4 against sac_te4, and against the variants without a target entropy
    assert s["paired"]["ipk_te4 - sac_te4"]["all_epochs"]["mean"] == pytest.approx(20.0)
    assert {"ipk_te4 - basic", "ipk_te4 - prior", "ipk_te4 - pilco"} <= set(s["paired"])
    assert s["paired"]["ipk - pilco"]["all_epochs"]["n"] == PILCO_SEEDS  # paired on PILCO's seeds
    # sample efficiency: PILCO (basic − 50) never reaches basic's level, IPK-MBPO does at once
    basic = [[episodes_of("basic", k, e, "tracking").mean() for e in range(1, EPOCHS + 1)] for k in range(SEEDS)]
    assert s["levels"]["basic"] == pytest.approx(np.mean(basic))
    pilco = s["headline"]["pilco"]["reach"]["basic"]
    assert pilco["epoch"] is None and pilco["reached"] == 0 and pilco["n"] == PILCO_SEEDS
    assert (
        s["headline"]["ipk"]["reach"]["basic"]["epoch"] == 1 and s["headline"]["ipk"]["reach"]["basic"]["reached"] == 5
    )
    assert "basic" not in s["headline"]["basic"]["reach"] and "prior" not in s["headline"]["prior"]["reach"]
    # the prior's part
    assert s["prior_part"]["zeta_bas"]["ipk"]["by_epoch"]["2"] == pytest.approx(0.5)
    assert s["prior_part"]["kl"]["ipk_stored"]["by_epoch"]["3"] == pytest.approx(4.0)
    assert s["ablations"]["ipk - ipk_zeta1"]["all_epochs"]["mean"] == pytest.approx(8.0)
    assert s["ablations"]["ipk - ipk_stored"]["window"]["mean"] == pytest.approx(2.0)
    assert s["actor_alone"]["ipk.actor - prior"]["lead"]["ahead_from"] == 1
    assert "ipk.actor - sac_matched" in s["actor_alone"]
    # the answer, and the record's gaps (PILCO's 3 seeds are all it ran)
    answer = s["answer"]["ipk"]
    assert "IPK-MBPO learns faster than SAC (H̄=−2)" in answer and "its lead ends at epoch 4" in answer
    assert "never ahead of MBPO (H̄=−2)" in answer and "MBPO (H̄=−2) ahead from epoch 1" in answer
    missing = ["sac_matched_te4", "mbpo_te4", "mbpo_matched_te4", "ipk_mbpo_rollouts"]
    assert s["record"]["missing_variants"] == missing
    assert s["record"]["missing_seeds"] == {} and s["record"]["short"] == {}
    headline = (out / "headline.md").read_text()
    assert answer in headline and "lead ends, H̄=−4" in headline and "| PILCO |" in headline
    assert "ends at epoch 4 (ahead at 3 of 6 epochs, last at epoch 3)" in headline
    tables = (out / "paper_tables.md").read_text()
    assert answer in tables and "IPK-MBPO − IPK-MBPO (ζ_bas = 1)" in tables and "ζ_bas, the prior's weight" in tables


def test_an_incomplete_record_is_reported_not_fatal(tmp_path):
    out = write_dataset(tmp_path, modes=("tracking",))
    folder = out / "tracking"
    (folder / "sac" / "seed4.csv").unlink()
    cut = folder / "ipk" / "seed2.csv"
    cut.write_text("\n".join(cut.read_text().splitlines()[:4]) + "\n")  # epochs 1–3
    (folder / "sac_matched" / "seed7.csv").write_bytes(b"\xff\xfe\x00 not a csv")
    (folder / "basic" / "seed9.csv").write_text("")
    (out / "timing.json").write_text(json.dumps({"epochs": 30}))
    # Mode II: two variants with no epoch in common
    for variant, epoch in (("sac", 5), ("ipk", 1)):
        (out / "distance" / variant).mkdir(parents=True)
        (out / "distance" / variant / "seed0.csv").write_text(f"epoch,eval_return\n{epoch},1.0\n")
    report.main(["--out", str(out), "--n-boot", "200"])  # the figures too
    summary = json.loads((out / "paper_summary.json").read_text())
    s, rec = summary["tracking"], summary["tracking"]["record"]
    assert s["common_epochs"] == [1, 3] and s["paired"]["ipk - sac"]["all_epochs"]["n"] == 4
    assert not rec["complete"] and rec["epochs"] == 30 and rec["missing_seeds"] == {"sac": [4]}
    assert rec["short"]["ipk"]["2"] == {"last": 3, "missing": 27}
    assert rec["unreadable"] == ["tracking/basic/seed9.csv", "tracking/sac_matched/seed7.csv"]
    assert "distance" in summary and "headline" not in summary["distance"]
    tables, headline = (out / "paper_tables.md").read_text(), (out / "headline.md").read_text()
    for text in (tables, headline):
        assert "**Record incomplete**" in text and "Missing seeds: `sac` 4." in text
        assert "seed 2 (to epoch 3, 27 missing)" in text and "No readable epoch in: tracking/basic/seed9.csv" in text
        assert "No epoch is logged by every variant: no statistics." in text
    assert (out / "tracking_lead.png").exists()


def test_report_numbers(full):
    out, summary = full
    assert set(summary) == {"tracking", "distance"}
    for mode, s in summary.items():
        assert s["common_epochs"] == [1, EPOCHS] and s["window"] == [EPOCHS - 4, EPOCHS]  # the last 5
        d = s["paired"]["ipk - sac"]["window"]
        assert d["mean"] == pytest.approx(10.0) and d["low"] <= 10.0 + 1e-9 and d["high"] >= 10.0 - 1e-9
        assert d["high"] - d["low"] < 1e-6 and d["ahead"] == 5 and d["n"] == 5
        assert s["paired"]["ipk - sac_matched"]["window"]["mean"] == pytest.approx(13.0)
        assert {"ipk - prior", "ipk - basic"} <= set(s["paired"])
        # the actor alone = prior + 5 at every epoch
        actor = s["actor_alone"]["ipk.actor - prior"]
        assert set(actor["by_epoch"]) == {str(e) for e in range(1, EPOCHS + 1)}
        assert all(r["mean"] == pytest.approx(5.0) and r["ahead"] == 5 for r in actor["by_epoch"].values())
        # IQM of the pooled 5 seeds × 5 epochs × 4 episodes (100 values: the middle 50 exactly)
        pooled = np.sort(
            np.concatenate([episodes_of("sac", k, e, mode) for k in range(SEEDS) for e in range(2, EPOCHS + 1)])
        )
        iq = s["headline"]["sac"]["iqm_window"]
        assert iq["iqm"] == pytest.approx(pooled[25:75].mean()) and iq["low"] <= iq["iqm"] <= iq["high"]
        assert iq["episodes"] == 100
        assert s["headline"]["ipk"]["iqm_window"]["iqm"] == pytest.approx(pooled[25:75].mean() + 10.0)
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
    assert s["common_epochs"] == [1, 4] and s["window"] == [1, 4] and s["beyond_common_range"]["ipk"] == EPOCHS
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


def record_inputs(tmp_path: pathlib.Path) -> pathlib.Path:
    """The record's CSVs and the files the report reads beside them, without anything it writes."""
    out = tmp_path / "paper"
    for mode in ("tracking", "distance"):
        shutil.copytree(RECORD / mode, out / mode)
    shutil.copy(RECORD / "timing.json", out)
    return out


def test_the_records_tables_are_what_the_report_draws(tmp_path):
    out = record_inputs(tmp_path)
    report.write_report(out, figures=False)
    for name in ("headline.md", "paper_tables.md", "paper_summary.json"):
        assert (out / name).read_bytes() == (RECORD / name).read_bytes(), name


@pytest.mark.slow
def test_the_records_figures_are_what_the_report_draws(tmp_path):
    out = record_inputs(tmp_path)
    report.main(["--out", str(out)])
    drawn = sorted(p.name for p in out.glob("*") if p.suffix in (".png", ".pdf", ".md"))
    assert drawn == sorted(
        p.name for p in RECORD.glob("*") if p.suffix in (".png", ".pdf", ".md") and p.name != "README.md"
    )
    for name in drawn:
        assert (out / name).read_bytes() == (RECORD / name).read_bytes(), name
