"""WoodScape's public release as it is: no distance ground truth, two cars' crop boxes by frame id, the split
files beside the authors' code, pairs recorded standing still; training validates without distance, and
evaluate and predict work on it (tests/woodscape_release.py writes the folder)."""

from __future__ import annotations

import json
import re
import shutil

import cv2
import numpy as np
import pytest
import torch

from syndist import cli, data, train
from syndist import config as config_module
from syndist.checkpoint import load_model
from syndist.config import ConfigError, config_from_dict, load_config
from syndist.evaluation import evaluate_model, evaluation_notes, photometric_validation
from syndist.models.syndistnet import SynDistNet, SynDistNetConfig
from syndist.pipeline import synthetic_camera
from tests.train_helpers import tiny_dataset
from tests.woodscape_release import CAMERAS, STATIONARY, TRAIN_IDS, VAL_IDS, write_release

pytestmark = pytest.mark.usefixtures("one_thread")

# The authors' loader's boxes (omnidet/data_loader/woodscape_loader.py, cropped_coords), written out here
# rather than read from syndist.data, so that a typo there fails this test.
CAR1 = {"FV": (114, 110, 1176, 610), "RV": (186, 203, 1105, 630)}
CAR2 = {"FV": (160, 272, 1030, 677), "RV": (285, 187, 1000, 572)}

RUN = ["data.source=woodscape", "data.width=64", "data.height=32", "data.batch_size=2", "data.cameras=[FV, RV]",
       "data.workers=0", "model.use_attention=false", "model.use_semantic_guidance=false",
       "masking.use_masking=false", "run.device=cpu", "run.threads=1", "run.log_every=1", "init_distance=2.0",
       "optim.name=adam"]
"""A small network with a semantic head (mIoU is what the release can measure), on 64×32 images."""


@pytest.fixture(scope="module")
def release(module_tmp):
    return write_release(module_tmp / "release")


def run_overrides(release, out, *extra: str) -> list[str]:
    return [*RUN, f"data.root={release.root}", f"data.train_split={release.split('train')}",
            f"data.val_split={release.split('val')}", f"run.out={out}", *extra]


def test_the_crop_box_follows_the_car_by_frame_id(release):
    """Below frame 6054 the first car's box, from it on the second car's: the same pixels as slicing the
    1280×966 original with the authors' numbers, and the camera cropped with them."""
    cropped = data.WoodScapeDataset(release.root, release.split("train"), cameras=CAMERAS, size=None)
    full = data.WoodScapeDataset(release.root, release.split("train"), cameras=CAMERAS, size=None, crop=False)
    for name in ("06053_FV", "06053_RV", "06054_FV", "06054_RV", "00020_RV", "06100_RV"):
        camera = name.split("_")[1]
        left, top, right, bottom = (CAR1 if int(name[:5]) < 6054 else CAR2)[camera]
        a, b = full[full.names.index(name)], cropped[cropped.names.index(name)]
        assert torch.equal(b["image"], a["image"][:, top:bottom, left:right]), name
        assert torch.equal(b["semantic"], a["semantic"][top:bottom, left:right]), name
        assert (b["camera"].width, b["camera"].height) == (right - left, bottom - top)
        point = torch.tensor([[[1.0], [0.5], [4.0]]])
        pa, _ = a["camera"].project(point)
        pb, _ = b["camera"].project(point)
        assert torch.allclose(pb, pa - torch.tensor([[[left], [top]]], dtype=torch.float32), atol=1e-3, rtol=0)
    # the rear camera's box of the second car ends 58 rows higher: those rows are its body
    assert CAR1["RV"][3] - CAR2["RV"][3] == 58


def test_a_syndist_generate_folder_keeps_the_first_cars_boxes(release, tmp_path):
    """The synthetic world's rig is the first car's: a folder with synthetic.json is cropped with it at any
    frame id."""
    synthetic = tmp_path / "synthetic"
    synthetic.mkdir()
    for folder in release.root.iterdir():
        (synthetic / folder.name).symlink_to(folder)
    (synthetic / "synthetic.json").write_text("{}", encoding="utf-8")
    dataset = data.WoodScapeDataset(synthetic, release.split("train"), cameras=("RV",), size=None)
    item = dataset[dataset.names.index("06054_RV")]
    left, top, right, bottom = CAR1["RV"]
    assert tuple(item["image"].shape[1:]) == (bottom - top, right - left)


def test_explicit_boxes_by_frame_id(release):
    boxes = {"RV": [0, 0, 640, 483], "RV@6100": [640, 483, 1280, 966]}
    dataset = data.WoodScapeDataset(release.root, release.split("train"), cameras=("RV", "FV"), size=None, crop=boxes)
    full = data.WoodScapeDataset(release.root, release.split("train"), cameras=("RV", "FV"), size=None, crop=False)
    for name, (left, top, right, bottom) in (("06054_RV", (0, 0, 640, 483)), ("06100_RV", (640, 483, 1280, 966))):
        assert torch.equal(dataset[dataset.names.index(name)]["image"],
                           full[full.names.index(name)]["image"][:, top:bottom, left:right])
    assert dataset[dataset.names.index("06054_FV")]["image"].shape[1:] == (966, 1280)  # FV: no box given
    from syndist.woodscape import woodscape_camera  # the on-the-fly synthetic source takes the same boxes

    expected = woodscape_camera("FV").crop(0, 0, 640, 483).resize(64, 32)
    assert torch.equal(synthetic_camera(64, 32, crop={"FV": (0, 0, 640, 483)}).k, expected.k)
    config = load_config(None, ["data.crop={FV: [114, 110, 1176, 610], FV@6054: [160, 272, 1030, 677]}"])
    assert config.data.crop == {"FV": (114, 110, 1176, 610), "FV@6054": (160, 272, 1030, 677)}
    assert config_from_dict(train.TrainConfig, train.config_to_dict(config)) == config


@pytest.mark.parametrize("crop, message", [
    ({"RV": [186, 203, 1105, 1030]}, "data.crop.RV: expected [left, top, right, bottom] inside the 1280×966 image "
                                     "(0 ≤ left < right ≤ 1280, 0 ≤ top < bottom ≤ 966), got (186, 203, 1105, 1030)"),
    ({"RV@6054": [300, 187, 285, 572]}, "data.crop.RV@6054: expected [left, top, right, bottom] inside the "
                                        "1280×966 image (0 ≤ left < right ≤ 1280, 0 ≤ top < bottom ≤ 966), got "
                                        "(300, 187, 285, 572)"),
    ({"XV": [0, 0, 1, 1]}, "data.crop: expected keys CAM or CAM@FIRST_FRAME with CAM one of FV, MVL, MVR, RV "
                           "(e.g. RV@6054), got 'XV'"),
    ({"RV": [0, 0, 1]}, "data.crop.RV: expected a list of 4, got [0, 0, 1]"),
])
def test_a_bad_crop_box_is_refused_naming_its_key(crop, message):
    with pytest.raises(ConfigError) as error:
        load_config(None, [f"data.crop={json.dumps(crop)}"])
    assert str(error.value) == message


def test_crop_settings_that_are_not_boxes():
    with pytest.raises(ValueError, match=r"^crop: expected true, false or a mapping CAM → \[left, top, right, "
                                         r"bottom\], got 'FV'$"):
        data.crop_boxes("FV")
    with pytest.raises(ValueError, match=r"^crop.FV: expected \[left, top, right, bottom\] inside the 1280×966"):
        data.crop_boxes({"FV": [0.5, 0, 100, 100]})  # whole pixels only
    with pytest.raises(ConfigError, match=r"^x: expected a mapping, got \[1\]$"):
        config_module._convert("x", dict[str, int], [1])
    assert data.sample_crop(data.crop_boxes(True), "garage_FV.png") == CAR1["FV"]  # no frame id: frame 0
    assert data.sample_crop(data.crop_boxes(True), "06054_MVL") == (327, 7, 1096, 410)
    assert data.sample_crop(data.crop_boxes(False), "06054_RV") is None


def test_the_authors_split_files_are_read_from_their_own_folder(release):
    lines = release.split("val").read_text(encoding="utf-8").splitlines()
    assert lines[0] == "00102_FV.png"  # the authors' format
    dataset = data.WoodScapeDataset(release.root, str(release.split("val")), cameras=CAMERAS)
    assert dataset.names == [line.removesuffix(".png") for line in lines]
    assert all("distance_gt" not in dataset[i] and "pose_gt" not in dataset[i] for i in range(len(dataset)))


def test_a_split_line_naming_a_missing_image_is_named(release):
    """The authors' test.txt lists the held-out benchmark frames, which the public release lacks."""
    test = release.split("test")
    image = release.root / "rgb_images" / "00000_FV.png"
    with pytest.raises(data.DatasetError, match=f"^{re.escape(str(test))}:1: 00000_FV.png: no such image "
                                                f"{re.escape(str(image))}$"):
        data.WoodScapeDataset(release.root, test, cameras=CAMERAS)
    with pytest.raises(data.DatasetError, match=f"^{re.escape(str(test))}: no samples"):
        data.WoodScapeDataset(release.root, test, cameras=CAMERAS, skip_missing=True)


def test_pairs_recorded_standing_still_are_left_out(release):
    split = release.split("train")
    kept = data.WoodScapeDataset(release.root, split, cameras=CAMERAS, min_speed_kmh=0.0)
    assert len(kept) == 2 * len(TRAIN_IDS) and kept.stationary == []
    moving = data.WoodScapeDataset(release.root, split, cameras=CAMERAS, min_speed_kmh=1.0)
    assert moving.stationary == [STATIONARY] and STATIONARY not in moving.names
    assert len(moving) == len(kept) - 1
    assert float(kept[kept.names.index(STATIONARY)]["displacement"]) == 0.0  # no parallax at all
    with pytest.raises(data.DatasetError, match=f"^{re.escape(str(split))}: every one of its 10 pairs is slower "
                                                r"than 1000 km/h \(min_speed_kmh\): no parallax to learn from$"):
        data.WoodScapeDataset(release.root, split, cameras=CAMERAS, min_speed_kmh=1000.0)
    with pytest.raises(ValueError, match=r"^min_speed_kmh: expected a number ≥ 0, got -1$"):
        data.WoodScapeDataset(release.root, split, min_speed_kmh=-1)
    with pytest.raises(ConfigError, match=r"^data.min_speed_kmh: expected a number ≥ 0, got -1.0$"):
        load_config(None, ["data.min_speed_kmh=-1"])


def _small_network() -> SynDistNet:
    torch.manual_seed(0)
    return SynDistNet(SynDistNetConfig(use_attention=False, use_semantic_guidance=False)).eval()


def test_evaluation_without_ground_truth_measures_what_it_can(release):
    """Batches without distance_gt give mIoU and are counted; beside batches with it, the distance measures
    are those of the batches with it alone."""
    model = _small_network()
    real = data.WoodScapeDataset(release.root, release.split("val"), cameras=CAMERAS, size=(64, 32))
    synthetic = data.WoodScapeDataset(tiny_dataset(), "test", size=(64, 32))
    without = [data.collate([real[0], real[1]]), data.collate([real[2], real[3]])]
    with_truth = [data.collate([synthetic[0], synthetic[1]])]
    alone = evaluate_model(model, without, 40.0)
    assert set(alone) == {"images", "images_without_distance_gt", "miou"}
    assert alone["images"] == alone["images_without_distance_gt"] == 4
    truth_only = evaluate_model(model, with_truth, 40.0)
    mixed = evaluate_model(model, with_truth + without, 40.0)
    for key in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"):
        assert mixed[key] == pytest.approx(truth_only[key], rel=1e-6, abs=0)
    assert mixed["images"] == 6 and mixed["images_without_distance_gt"] == 4
    notes = evaluation_notes({"model": alone, "mixed": mixed})
    assert notes == ["model: none of the 4 images has distance ground truth (distance_gt; the public WoodScape "
                     "release has none): no distance measure (Abs Rel, RMSE, δ); measured: mIoU",
                     "mixed: 4 of 6 images have no distance ground truth (distance_gt); the distance measures are "
                     "those of the others"]


def test_photometric_validation_leaves_the_run_as_it_was(release):
    """No gradient, the networks back in training mode with their batch-norm statistics untouched, and the
    global random state unchanged (a resumed run validates where the first did not)."""
    config = load_config(None, run_overrides(release, "unused"))
    objective = train.SynDistObjective(config)
    objective.train()
    before = {k: v.clone() for k, v in objective.state_dict().items()}
    real = data.WoodScapeDataset(release.root, release.split("val"), cameras=CAMERAS, size=(64, 32))
    loader = train.make_loader(real, batch_size=2)
    torch.manual_seed(123)
    state = torch.get_rng_state()
    first = photometric_validation(objective, loader, seed=7)
    assert torch.equal(torch.get_rng_state(), state)
    assert objective.training and all(p.grad is None for p in objective.parameters())
    assert all(torch.equal(v, before[k]) for k, v in objective.state_dict().items())
    assert set(first) == {"photometric"} and 0 < first["photometric"] < 1  # DSSIM and |Î − I| of [0, 1] images
    assert photometric_validation(objective, loader, seed=7) == first  # seeded: the same every time


@pytest.mark.train
def test_train_resume_evaluate_predict_on_the_release(release, tmp_path, capsys):
    """`syndist train` with the authors' split files validates (photometric loss and mIoU) where the old code
    stopped at the first evaluation; `--resume auto` goes on past the next; `evaluate` reports the same
    photometric loss and says what it cannot measure; `predict` crops each car's body by frame id."""
    run = tmp_path / "run"
    overrides = run_overrides(release, run, "schedule.max_steps=2", "run.eval_every=1", "run.checkpoint_every=2")
    assert cli.main(["train", "--set", *overrides]) == 0
    said = capsys.readouterr()
    assert "training: left out 1 of 10 pairs slower than 1 km/h, standing still (data.min_speed_kmh)" in said.err
    assert cli.main(["train", "--set", *overrides[:-3], "schedule.max_steps=3", "run.eval_every=1",
                     "--resume", "auto"]) == 0
    said = capsys.readouterr()
    assert f"resumed from {run / 'checkpoints' / 'step_0000002.pt'} at step 2" in said.err
    logged = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    evaluations = [r for r in logged if "eval" in r]
    assert [r["step"] for r in evaluations] == [1, 2, 2, 3, 3]  # each step, and each run's end
    for record in evaluations:
        assert {"photometric", "miou", "images_without_distance_gt"} <= set(record["eval"])
        assert "abs_rel" not in record["eval"] and record["eval"]["images"] == 2 * len(VAL_IDS)
        assert np.isfinite(record["eval"]["photometric"])
    checkpoint = run / "checkpoints" / "step_0000003.pt"
    metrics = tmp_path / "metrics.json"
    assert cli.main(["evaluate", "--checkpoint", str(checkpoint), "--layout", "woodscape", "--data", str(release.root),
                     "--split", str(release.split("val")), "--batch-size", "2", "--out", str(metrics)]) == 0
    out = capsys.readouterr().out
    assert ("syndist evaluate: model: none of the 4 images has distance ground truth (distance_gt; the public "
            "WoodScape release has none): no distance measure (Abs Rel, RMSE, δ); measured: mIoU and the "
            "photometric loss") in out
    model = json.loads(metrics.read_text())["model"]
    assert "abs_rel" not in model and model["images"] == 4
    assert model["photometric"] == pytest.approx(evaluations[-1]["eval"]["photometric"], rel=1e-5, abs=0)
    assert model["miou"] == pytest.approx(evaluations[-1]["eval"]["miou"], rel=1e-9, abs=0)
    predictions = tmp_path / "predictions"
    assert cli.main(["predict", "--checkpoint", str(checkpoint), "--input", str(release.root / "rgb_images"),
                     "--out", str(predictions)]) == 0
    # predict's input for 06054_RV is the dataset's: the second car's box, resized to the network's 64×32
    net, _ = load_model(checkpoint)
    dataset = data.WoodScapeDataset(release.root, release.split("train"), cameras=("RV",), size=(64, 32))
    for name in ("06053_RV", "06054_RV"):
        with torch.no_grad():
            distance = net(dataset[dataset.names.index(name)]["image"][None])["distance"][0]
        written = cv2.imread(str(predictions / f"{name}_distance_raw.png"), cv2.IMREAD_UNCHANGED)
        assert written.shape == (32, 64)
        assert np.abs(written.astype(np.float64) / 256 - distance[0].numpy()).max() < 1 / 256, name


def test_bad_input_stops_the_run_before_anything_is_written(release, tmp_path, capsys):
    """A crop box outside the image (named with its configuration file), a split line naming a missing
    image, and an ImageNet file that is not there: each an error naming the file, and no run folder."""
    run = tmp_path / "run"
    config = tmp_path / "woodscape.yaml"
    config.write_text("data:\n  crop:\n    RV@6054: [285, 187, 1000, 1000]\n", encoding="utf-8")
    assert cli.main(["train", "--config", str(config), "--set", *run_overrides(release, run)]) == 2
    assert capsys.readouterr().err.startswith(f"syndist train: {config}: data.crop.RV@6054: expected [left, top, "
                                              "right, bottom] inside the 1280×966 image")
    assert cli.main(["train", "--set", *run_overrides(release, run, "data.crop={RV: [0, 0, 2000, 966]}")]) == 2
    assert capsys.readouterr().err.startswith("syndist train: data.crop.RV: expected")  # from --set: no file
    test = release.split("test")
    assert cli.main(["train", "--set", *run_overrides(release, run, f"data.val_split={test}")]) == 1
    assert f"{test}:1: 00000_FV.png: no such image" in capsys.readouterr().err
    missing = tmp_path / "resnet18-f37072fd.pth"
    assert cli.main(["train", "--set", *run_overrides(release, run, f"model.pretrained={missing}")]) == 1
    err = capsys.readouterr().err
    assert (f"syndist train: pretrained: {missing}: no such file; it names torchvision's ImageNet weights, which "
            "syndist never downloads") in err, err
    assert not run.exists()


@pytest.mark.train
def test_a_missing_validation_split_is_said_and_training_goes_on(release, tmp_path, capsys):
    """Without val.txt (the release has none in its folder) the run trains without validation and says so."""
    root = tmp_path / "woodscape"
    shutil.copytree(release.root, root, symlinks=True)
    run = tmp_path / "run"
    overrides = run_overrides(release, run, f"data.root={root}", "data.val_split=val", "schedule.max_steps=1")
    assert cli.main(["train", "--set", *overrides]) == 0
    assert f"no validation ({root / 'val.txt'}: no such split file; data.val_split names the split)" in \
        capsys.readouterr().err
