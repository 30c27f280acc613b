"""The learned detector (issue "Learned detector"): the shipped weights, decoding, the
dataset format, training, and its accuracy against the colour detector."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from harvester.app.cli import main
from harvester.app.evaluation.detector import (
    evaluate_detector,
    frame_of,
    score_detections,
    touching,
)
from harvester.config import Config, ConfigError, load_config
from harvester.perception import dataset as ds
from harvester.perception.detector import Detection
from harvester.perception.learned import (
    SHIPPED_WEIGHTS,
    DecodeParams,
    LearnedDetector,
    ModelMeta,
    WeightsError,
    decode,
    load_weights,
    save_weights,
)
from harvester.perception.pipeline import make_detector, perceive
from harvester.perception.training import TrainParams, lr_factor, train
from sim_drivers import dataset as simds

# --------------------------------------------------------------------------------------
# Small synthetic samples (no simulator)
# --------------------------------------------------------------------------------------


def _disc_sample(name: str = "s", size: tuple[int, int] = (96, 160)) -> ds.Sample:
    """Two touching red discs and a green one on grey."""
    h, w = size
    rgb = np.full((h, w, 3), 150, np.uint8)
    inst = np.zeros((h, w), np.uint16)
    vv, uu = np.mgrid[0:h, 0:w]
    for k, (cv, cu, r) in enumerate(((48, 50, 16), (48, 81, 15)), start=1):
        disc = (vv - cv) ** 2 + (uu - cu) ** 2 <= r * r
        rgb[disc] = (200, 30, 40)
        inst[disc & (inst == 0)] = k
    rgb[(vv - 40) ** 2 + (uu - 130) ** 2 <= 144] = (60, 140, 50)
    return ds.Sample(name, rgb, inst, {1: 1.0, 2: 0.7})


def test_make_targets_centres_and_offsets() -> None:
    sample = _disc_sample()
    t = ds.make_targets(sample, 0.5)
    assert t.rgb.shape == (48, 80, 3) and t.fg.shape == (48, 80)
    # centroids of the full-size discs, mapped to the half-size image's pixel centres
    for (cv, cu), k in zip(t.centres, (1, 2), strict=True):
        rows, cols = np.nonzero(sample.instances == k)
        assert cv == pytest.approx((rows.mean() + 0.5) * 0.5 - 0.5, abs=1e-5)
        assert cu == pytest.approx((cols.mean() + 0.5) * 0.5 - 0.5, abs=1e-5)
        assert t.heat[round(cv), round(cu)] == 1.0
    assert np.count_nonzero(t.heat == 1.0) == 2
    # every foreground pixel's offset points at its own disc's centre
    lab = cv2.resize(sample.instances, (80, 48), interpolation=cv2.INTER_NEAREST)
    vs, us = np.nonzero(lab == 2)
    np.testing.assert_allclose(vs + t.offset[0, vs, us], t.centres[1, 0], atol=1e-4)
    np.testing.assert_allclose(us + t.offset[1, vs, us], t.centres[1, 1], atol=1e-4)
    assert np.all(t.offset[:, lab == 0] == 0) and np.array_equal(t.fg > 0, lab > 0)


def test_decode_splits_pixels_between_the_centres_their_votes_reach() -> None:
    h, w = 20, 30
    fg = np.zeros((h, w), np.float32)
    fg[5:15, 3:27] = 0.9
    heat = np.zeros((h, w), np.float32)
    heat[10, 8], heat[10, 21] = 0.8, 0.6
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    left = uu < 14  # the true boundary is at column 14, not at the midpoint 14.5
    offset = np.stack([10 - vv, np.where(left, 8 - uu, 21 - uu)])
    labels, scores = decode(fg, heat, offset, DecodeParams(min_area=5))
    assert labels.max() == 2 and scores.tolist() == pytest.approx([0.8, 0.6])
    assert np.all(labels[5:15, 3:14] == 1) and np.all(labels[5:15, 14:27] == 2)
    assert np.all(labels[fg < 0.5] == 0)
    # a low heat peak is no centre; a small instance is dropped
    _, none = decode(fg, heat * 0.2, offset, DecodeParams())
    assert len(none) == 0
    labels, scores = decode(fg, heat, offset, DecodeParams(min_area=121))
    assert labels.max() == 1 and np.count_nonzero(labels) == 130


def test_score_detections_exact() -> None:
    sample = _disc_sample()
    exact = Detection((0, 0, 160, 96), sample.instances == 1, 1.0)
    merged = Detection((0, 0, 160, 96), sample.instances > 0, 0.9)
    wrong = Detection((0, 0, 160, 96), sample.rgb[:, :, 1] == 140, 0.5)  # the green disc
    t = score_detections([exact, wrong], sample)
    assert (t.detections, t.true_detections) == (2, 1)
    assert t.categories["all"].berries == 2 and t.categories["all"].matched == 1
    assert t.categories["all"].iou_sum == pytest.approx(1.0)
    assert t.categories["partly occluded"].berries == 1  # berry 2 is 70 % visible
    assert t.categories["touching"].berries == 2
    t = score_detections([merged], sample)
    a1, a2 = (np.count_nonzero(sample.instances == k) for k in (1, 2))
    assert t.categories["all"].iou_sum == pytest.approx(a1 / (a1 + a2) + a2 / (a1 + a2))
    assert t.categories["all"].matched == 1  # the merge matches the larger one (IoU > 0.5)
    assert touching(sample.instances) == {1, 2}


def test_lr_schedule() -> None:
    assert lr_factor(0, 100) == pytest.approx(0.2)
    assert lr_factor(4, 100) == pytest.approx(1.0)
    assert lr_factor(99, 100) < 0.01


# --------------------------------------------------------------------------------------
# Dataset folders
# --------------------------------------------------------------------------------------


def test_dataset_round_trip(tmp_path) -> None:
    sample = replace(_disc_sample("a"), depth=np.full((96, 160), 0.4321, np.float32))
    ds.write_dataset(tmp_path, [sample], source="test")
    names = ds.dataset_names(tmp_path)
    assert names == ["a"]
    back = ds.read_sample(tmp_path, "a")
    assert np.array_equal(back.rgb, sample.rgb)
    assert np.array_equal(back.instances, sample.instances)
    assert back.visible == {1: 1.0, 2: 0.7}
    assert np.allclose(back.depth, 0.432)


def test_dataset_errors_name_the_file(tmp_path) -> None:
    ds.write_dataset(tmp_path, [_disc_sample("a"), _disc_sample("b")], source="test")
    (tmp_path / "masks" / "b.png").unlink()
    with pytest.raises(ds.DatasetError, match=r"masks/b\.png: missing"):
        ds.dataset_names(tmp_path)
    cv2.imwrite(str(tmp_path / "masks" / "b.png"), np.zeros((10, 10), np.uint16))
    with pytest.raises(ds.DatasetError, match=r"b\.png: 10x10 does not match"):
        ds.read_sample(tmp_path, "b")
    cv2.imwrite(str(tmp_path / "masks" / "b.png"), np.zeros((96, 160, 3), np.uint8))
    with pytest.raises(ds.DatasetError, match="one-channel"):
        ds.read_sample(tmp_path, "b")
    (tmp_path / "dataset.json").write_text('{"format": "other"}')
    with pytest.raises(ds.DatasetError, match=r"dataset\.json: format is 'other'"):
        ds.dataset_names(tmp_path)
    with pytest.raises(ds.DatasetError, match="no such dataset folder"):
        ds.dataset_names(tmp_path / "nope")


# --------------------------------------------------------------------------------------
# Weights files
# --------------------------------------------------------------------------------------


def test_the_shipped_weights_load() -> None:
    assert SHIPPED_WEIGHTS.stat().st_size < 4_000_000  # "a few MB at most"
    model, meta = load_weights(SHIPPED_WEIGHTS)
    assert not model.training and meta.scale == 0.25
    trained = dict(meta.trained)
    assert trained["command"].startswith("harvester train-detector --sim ")
    assert trained["seed"] == "1"


def test_bad_weights_files_are_refused(tmp_path) -> None:
    with pytest.raises(WeightsError, match="no such weights file"):
        load_weights(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a zip")
    with pytest.raises(WeightsError, match=r"junk\.pt: not a torch weights file"):
        load_weights(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(WeightsError, match="not a harvester-berrynet weights file"):
        load_weights(other)
    model, meta = load_weights(SHIPPED_WEIGHTS)
    wrong = tmp_path / "wrong.pt"
    save_weights(wrong, model, replace(meta, widths=(8, 8, 8, 8, 8)))
    with pytest.raises(WeightsError, match="do not fit the model"):
        load_weights(wrong)


def test_device_choice() -> None:
    from harvester.perception.learned import pick_device

    assert pick_device("cpu") == "cpu"
    assert pick_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            pick_device("cuda")


def test_configuration_selects_the_learned_detector(tmp_path) -> None:
    cfg = Config()
    cfg = replace(cfg, perception=replace(cfg.perception, detector="learned"))
    assert isinstance(make_detector(cfg.perception), LearnedDetector)
    bad = tmp_path / "bad.toml"
    bad.write_text('[perception]\ndetector = "yolo"\n')
    with pytest.raises(ConfigError, match=r"perception\.detector"):
        load_config(bad)
    missing = replace(cfg.perception, detector_weights=str(tmp_path / "none.pt"))
    with pytest.raises(WeightsError, match=r"none\.pt: no such weights file"):
        make_detector(missing)


# --------------------------------------------------------------------------------------
# Detection on a simulated frame, and training
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def heldout_sample() -> ds.Sample:
    return simds.sim_sample(simds.HELDOUT_SEEDS[0], "murano")


def test_detects_on_a_fixed_simulated_frame(heldout_sample) -> None:
    detector = LearnedDetector(device="cpu", min_area_px=Config().perception.min_area_px)
    dets = detector.detect(frame_of(heldout_sample))
    tally = score_detections(dets, heldout_sample)
    assert tally.categories["all"].berries >= 4
    assert tally.categories["all"].recall >= 0.9
    assert tally.precision >= 0.9
    assert tally.categories["all"].mask_iou >= 0.8
    assert [d.score for d in dets] == sorted((d.score for d in dets), reverse=True)


def test_perceive_with_the_learned_detector(heldout_sample) -> None:
    from sim_drivers.robot import SimRobot

    cfg = Config()
    cfg = replace(cfg, perception=replace(cfg.perception, detector="learned"))
    robot = SimRobot.from_seed(simds.HELDOUT_SEEDS[0], "murano", cfg)
    targets = perceive(robot.camera.capture(), robot.camera_to_arm, cfg)
    truth = robot.truth.berry_positions()
    ripe = [truth[b.id] for b in robot.world.scene.ripe_berries]
    assert len(targets) >= 4
    for t in targets:  # every target is within a berry radius of a true ripe berry
        assert min(np.linalg.norm(t.centre - p) for p in ripe) < 0.015


def _tiny_data() -> list[ds.Targets]:
    return [ds.make_targets(_disc_sample(str(i)), 1.0) for i in range(4)]


def test_a_tiny_training_run_reduces_the_loss() -> None:
    data = _tiny_data()
    params = TrainParams(batch=4, crop=(64, 96), seed=3, max_steps=25, lr=1e-2)
    result = train(data, params, ModelMeta(scale=1.0))
    assert result.steps == 25 and len(result.losses) == 25  # one batch per epoch here
    assert np.mean(result.losses[-5:]) < 0.6 * result.losses[0]


def test_training_is_reproducible_for_a_seed() -> None:
    data = _tiny_data()
    params = TrainParams(batch=2, crop=(64, 96), seed=5, max_steps=3)
    a = train(data, params, ModelMeta(scale=1.0)).model.state_dict()
    b = train(data, params, ModelMeta(scale=1.0)).model.state_dict()
    c = train(data, replace(params, seed=6), ModelMeta(scale=1.0)).model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_train_detector_command_on_a_dataset_folder(tmp_path, capsys) -> None:
    data = tmp_path / "data"
    ds.write_dataset(data, [_disc_sample(f"f{i}", (180, 320)) for i in range(5)], "test")
    out = tmp_path / "w.pt"
    rc = main(["train-detector", "--data", str(data), "--epochs", "1", "--max-steps", "2",
               "--out", str(out)])
    assert rc == 0
    _, meta = load_weights(out)
    trained = dict(meta.trained)
    assert trained["command"] == (
        f"harvester train-detector --data {data} --epochs 1 --batch 8 --seed 1 --max-steps 2"
    )
    assert "4 training, 1 held out" in trained["source"]
    assert "| recall all" in capsys.readouterr().out


def test_train_detector_reports_a_bad_folder(tmp_path, capsys) -> None:
    rc = main(["train-detector", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "w")])
    assert rc == 2
    assert "no such dataset folder" in capsys.readouterr().err


# --------------------------------------------------------------------------------------
# Accuracy (slow): the perception issue's goals, and the comparison with the colour detector
# --------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("cultivar", ["murano", "malling_centenary"])
def test_learned_detector_meets_the_perception_goals(cultivar) -> None:
    from harvester.app.evaluation.perception import (
        GOALS,
        PERCEPTION_SEEDS,
        evaluate,
        format_reports,
    )

    cfg = Config()
    cfg = replace(cfg, perception=replace(cfg.perception, detector="learned"))
    report = evaluate(cultivar, PERCEPTION_SEEDS, cfg)
    print(format_reports([report]))
    failed = {k: report.figures[k] for k, ok in report.passes().items() if not ok}
    assert not failed, f"{cultivar}: {failed} (goals {GOALS})"


@pytest.mark.slow
def test_learned_beats_colour_on_occluded_and_touching_berries() -> None:
    jobs = simds.sim_jobs(len(simds.HELDOUT_SEEDS), simds.HELDOUT_SEEDS[0])
    samples = list(simds.sim_samples(jobs, 2))
    pc = Config().perception
    colour = evaluate_detector(make_detector(pc), samples)
    learned = evaluate_detector(LearnedDetector(device="cpu", min_area_px=pc.min_area_px),
                                samples)
    for cat in ("partly occluded", "touching"):
        c, lrn = colour.categories[cat], learned.categories[cat]
        assert c.berries >= 30
        assert lrn.recall > c.recall, cat
    # The learned masks are better on partly occluded berries; on touching ones (simulator
    # version 3's frames) they are as good, not better: 0.900 against 0.901 on 94 berries,
    # where the colour detector loses 3 (a miss scores 0).
    assert learned.categories["partly occluded"].mask_iou > colour.categories[
        "partly occluded"].mask_iou
    assert learned.categories["touching"].mask_iou >= colour.categories["touching"].mask_iou - 0.01
    assert learned.precision >= 0.95
    assert learned.categories["all"].recall >= 0.95


def test_sim_dataset_and_detectors_commands(tmp_path, capsys) -> None:
    out = tmp_path / "sim"
    assert main(["sim", "dataset", "--frames", "2", "--first-seed", "9000", "--workers", "1",
                 "--out", str(out)]) == 0
    assert ds.dataset_names(out) == ["malling_centenary-9001", "murano-9000"]
    sample = ds.read_sample(out, "murano-9000")
    assert sample.depth is not None and sample.visible
    assert set(np.unique(sample.instances)) - {0} == set(sample.visible)
    capsys.readouterr()
    assert main(["sim", "detectors", "--frames", "2", "--workers", "1"]) == 0
    table = capsys.readouterr().out
    assert "| figure | colour | learned |" in table
    assert "| recall touching" in table and "| frames | 2 | 2 |" in table
