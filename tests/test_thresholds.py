"""Fitting the RoI thresholds to labelled blocks (largest Youden index per layer), the
ROC area, the two-proportion test, and labelling from the simulator's geometry."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from harvester.app.stats import two_proportion_z
from harvester.perception.thresholds import (
    candidate_thresholds,
    fit_layers,
    fit_threshold,
    layer_blocks,
    rates,
    roc_auc,
)


def test_youden_picks_the_best_cut_of_a_small_set():
    counts = np.array([0, 5, 40, 90, 120, 150, 300, 310, 500, 20])
    labels = np.array([0, 0, 0, 1, 0, 1, 1, 1, 1, 0], dtype=bool)
    fit = fit_threshold(counts, labels, layer=4)
    # cuts halfway between neighbouring counts: at 65 (between 40 and 90) TPR 5/5, FPR 1/5
    # (the 120) -> J 0.8; at 135 (between 120 and 150) TPR 4/5, FPR 0 -> J 0.8 too; ties go
    # to the smaller threshold
    assert (fit.threshold, fit.tpr, fit.fpr) == (65, 1.0, 0.2)
    assert fit.youden == pytest.approx(0.8)
    assert (fit.positives, fit.negatives) == (5, 5)
    # 24 of the 25 (positive, negative) pairs are ordered right
    assert fit.auc == pytest.approx(24 / 25)
    assert rates(counts, labels, 300) == (0.6, 0.0)


def test_auc_counts_ties_half():
    assert roc_auc(np.array([1, 1]), np.array([True, False])) == 0.5
    assert roc_auc(np.array([3, 1, 2, 2]), np.array([True, False, True, False])) == 0.875
    assert roc_auc(np.array([1, 2]), np.array([True, True])) == 0.5


def test_one_class_only_cannot_be_fitted():
    with pytest.raises(ValueError, match="layer 2"):
        fit_threshold(np.array([1, 2, 3]), np.zeros(3, dtype=bool), layer=2)


def test_fit_layers_on_a_fixed_labelled_set_gives_fixed_values():
    """Two targets. Layer 1: obstacles have 250 and 400 points, free blocks up to 180;
    layer 2 and 3: the C_C block (the target's own) is left out even though it is
    labelled and counted; layer 4: an obstacle with 60 points among free blocks of up to
    40."""
    counts = np.zeros((2, 4, 3, 3), dtype=np.int64)
    labels = np.zeros((2, 4, 3, 3), dtype=bool)
    counts[0, 0, 1, 1], labels[0, 0, 1, 1] = 250, True
    counts[1, 0, 0, 0], labels[1, 0, 0, 0] = 400, True
    counts[0, 0, 2, 2] = 180
    counts[:, 1, 1, 1], labels[:, 1, 1, 1] = 5000, False  # C_C of layer 2: ignored
    counts[0, 1, 0, 1], labels[0, 1, 0, 1] = 130, True
    counts[1, 1, 2, 0] = 90
    counts[0, 2, 1, 0], labels[0, 2, 1, 0] = 70, True
    counts[1, 2, 1, 2] = 75  # a free block with more points than the obstacle
    counts[0, 3, 1, 1], labels[0, 3, 1, 1] = 60, True
    counts[1, 3, 0, :] = (10, 40, 20)
    fits = fit_layers(counts, labels)
    # halfway between the largest free count and the smallest obstacle's: (180 + 250) / 2,
    # (90 + 130) / 2, (0 + 70) / 2 (the free block of 75 is above the obstacle: it stays a
    # false positive), (40 + 60) / 2
    assert [f.threshold for f in fits] == [215, 110, 35, 50]
    assert [(f.positives, f.negatives) for f in fits] == [(2, 16), (1, 15), (1, 15), (1, 17)]
    assert [f.tpr for f in fits] == [1.0, 1.0, 1.0, 1.0]
    assert fits[2].fpr == pytest.approx(1 / 15)
    assert list(candidate_thresholds(np.array([0, 0, 7, 10]))) == [4, 9, 11]
    assert [f.fpr for i, f in enumerate(fits) if i != 2] == [0.0, 0.0, 0.0]
    assert layer_blocks(counts, 2).shape == (2, 8) and layer_blocks(counts, 4).shape == (2, 9)


def test_two_proportion_z():
    z, p = two_proportion_z(50, 100, 60, 100)
    se = math.sqrt(0.55 * 0.45 * 0.02)
    assert z == pytest.approx(0.1 / se)
    assert p == pytest.approx(math.erfc(0.1 / se / math.sqrt(2)))
    assert p == pytest.approx(0.1552, abs=1e-4)
    assert two_proportion_z(0, 0, 1, 2) == (0.0, 1.0)
    assert two_proportion_z(3, 3, 4, 4) == (0.0, 1.0)


@pytest.mark.slow
def test_labelled_blocks_from_one_simulated_frame(tmp_path, capsys):
    """A murano start frame: every detected ripe berry gives counts and labels, the
    labels come from the bodies' surfaces (some blocks hold one, most do not), and the
    command writes a profile that loads as a configuration with the fitted thresholds."""
    from harvester.app.cli import main
    from harvester.app.evaluation.thresholds import labelled_set
    from harvester.config import Config, load_config

    data = labelled_set("murano", [30000, 30001], Config())
    assert data.targets >= 3 and data.counts.shape == data.labels.shape
    assert data.labels.any() and not data.labels.all()
    # many points mostly mean an obstacle (the rest: stems, which are not obstacles), no
    # points seldom (a body hidden behind the target): the counts carry the labels
    assert data.labels[data.counts >= 1000].mean() > 0.5
    assert data.labels[data.counts >= 1000].mean() > 3 * data.labels[data.counts == 0].mean()
    out = tmp_path / "fitted.toml"
    assert main(["sim", "fit-thresholds", "--frames", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| layer | in use |" in printed
    config = load_config(out)
    fits = fit_layers(data.counts, data.labels)
    assert config.roi.thresholds == tuple(f.threshold for f in fits)


def test_the_shipped_profile_loads():
    from harvester.config import load_config

    path = Path(__file__).resolve().parent.parent / "profiles" / "fitted-thresholds-murano.toml"
    assert load_config(path).roi.thresholds == (7, 1, 3, 3)
    assert "--first-seed 30000 --frames 100" in path.read_text()
    layer1 = path.with_name("fitted-layer1-murano.toml")
    # the fit's layer 1, the paper's layers 2-4
    assert load_config(layer1).roi.thresholds == (7, 100, 100, 300)
    malling = path.with_name("fitted-thresholds-malling.toml")
    assert load_config(malling).roi.thresholds == (6, 1, 1, 1)
    assert load_config(malling).harvest.release_before_descent == "never"
    assert "--cultivar malling_centenary --first-seed 30000 --frames 100" in malling.read_text()


@pytest.mark.slow
@pytest.mark.parametrize(("cultivar", "expected"), [("murano", (7, 1, 3, 3)),
                                                    ("malling_centenary", (6, 1, 1, 1))])
def test_the_shipped_profile_is_the_fit_of_its_seeds(tmp_path, cultivar, expected):
    """Fitting seeds 30000-30099 again gives the shipped profiles' values (malling on
    simulator version 5)."""
    from harvester.app.cli import main
    from harvester.config import load_config

    out = tmp_path / "again.toml"
    assert main(["sim", "fit-thresholds", "--cultivar", cultivar, "--first-seed", "30000",
                 "--frames", "100", "--out", str(out)]) == 0
    assert load_config(out).roi.thresholds == expected
