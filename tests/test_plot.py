"""python -m ipk_jax.plot: the bootstrap band, legends, run discovery and the files it writes."""

from __future__ import annotations

import numpy as np
import pytest

from ipk_jax.plot import bootstrap_band, colours_for, label_of, main, plot_paths


def test_bootstrap_band_is_seeded_and_brackets_the_mean():
    rng = np.random.default_rng(1)
    values = rng.normal(size=(5, 4)) + np.arange(4)
    mean, low, high = bootstrap_band(values, seed=0)
    np.testing.assert_allclose(mean, values.mean(0))
    assert np.all(low < mean) and np.all(mean < high) and np.all(high - low < values.max(0) - values.min(0))
    again = bootstrap_band(values, seed=0)
    assert all(np.array_equal(a, b) for a, b in zip((mean, low, high), again))
    one = bootstrap_band(values[:1])
    assert np.array_equal(one[1], one[0]) and np.array_equal(one[2], one[0])  # one run: no band
    with pytest.raises(ValueError, match="runs, points"):
        bootstrap_band(np.zeros(3))


def test_legends():
    assert [label_of(n) for n in ("ipk", "sac", "ipk_zeta1", "d0-1.5", "d0-2_zeta0.5")] == [
        "IPK-MBPO",
        "SAC",
        "IPK-MBPO (ζ_bas = 1)",
        "D0 = −1.5",
        "D0 = −2, ζ = 0.5",
    ]


def comparison(tmp_path):
    """A comparison folder: <out>/<variant>/seed<k>.csv (experiments/compare.py's layout)."""
    for variant in ("ipk", "sac"):
        (tmp_path / variant).mkdir(parents=True)
        for seed in range(3):
            lines = ["epoch,env_steps,eval_return,eval_actor_return,kl,zeta_bas"]
            lines += [f"{e},{1000 * e},{100 * e + seed},{50 * e},{1.0 + 0.1 * seed},{1 - 1e-5 * e}" for e in (1, 2, 3)]
            (tmp_path / variant / f"seed{seed}.csv").write_text("\n".join(lines) + "\n")
    return tmp_path


def test_figures_are_written_as_pdf_and_200_dpi_png(tmp_path):
    from PIL import Image

    out = tmp_path / "fig" / "f"
    written = plot_paths([comparison(tmp_path / "c")], ys=("eval_return", "kl", "zeta_bas"), out=out, d0=-1.5)
    assert sorted(p.name for p in written) == sorted(
        f"f-{y}.{s}" for y in ("eval_return", "kl", "zeta_bas") for s in ("pdf", "png")
    )
    assert all(p.read_bytes()[:4] == b"%PDF" for p in written if p.suffix == ".pdf")
    with Image.open(out.with_name("f-kl.png")) as png:
        assert round(png.info["dpi"][0]) == 200


def test_unknown_columns_and_empty_paths_are_refused(tmp_path, capsys):
    folder = comparison(tmp_path / "c")
    with pytest.raises(SystemExit) as stop:
        main([str(folder), "--y", "eval_retrun", "--out", str(tmp_path / "x")])
    assert stop.value.code == 2 and "eval_retrun" in capsys.readouterr().err
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    with pytest.raises(ValueError, match="no metrics.csv or seed"):
        plot_paths([tmp_path / "empty"])
    assert not (tmp_path / "x.png").exists()


def test_every_series_of_a_figure_gets_its_own_colour():
    labels = [
        "Basic controller",
        "IPK-MBPO",
        "IPK-MBPO (stored KL)",
        "IPK-MBPO (ζ_bas = 1)",
        "MBPO",
        "PILCO",
        "SAC",
        "SAC (G = 20)",
        "IPK-MBPO (actor alone)",
    ]
    colours = colours_for(labels)
    assert colours["IPK-MBPO (actor alone)"] == colours["IPK-MBPO"]  # the actor alone beside its fused series
    assert len({colours[label] for label in labels[:-1]}) == len(labels) - 1
    assert colours["PILCO"] == "C4" and colours["SAC"] == "C0"  # the algorithms keep their own
