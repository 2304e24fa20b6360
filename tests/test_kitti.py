"""KITTI as its downloads unpack (tests/kitti_release.py): the reader (JPEG images, the annotated depth's own
layout, the side letter, frames without depth, the eigen_benchmark split), and `syndist train` → `evaluate`
→ `predict` through the command line with monodepth2's protocol, checked against an independent
re-implementation of it."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from syndist import data
from tests.kitti_release import DATE, SPLITS, WITHOUT_DEPTH, drive_name, kitti_reference, make_kitti_release

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def release(module_tmp) -> Path:
    return make_kitti_release(module_tmp / "release")


def _drive(split: str) -> str:
    return f"{DATE}/{drive_name(SPLITS[split])}"


def _annotated(root: Path, split: str, frame: int, camera: str = "image_02") -> Path:
    part = "train" if split == "train" else "val"
    return root / "data_depth_annotated" / part / drive_name(SPLITS[split]) / "proj_depth" / "groundtruth" / \
        camera / f"{frame:010d}.png"


def _jpeg(root: Path, split: str, frame: int, camera: str = "image_02") -> np.ndarray:
    path = root / _drive(split) / camera / "data" / f"{frame:010d}.jpg"
    return cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1]


def test_release_is_laid_out_as_the_downloads_unpack(release):
    drive = release / _drive("test")
    assert sorted(p.suffix for p in (drive / "image_02" / "data").iterdir()) == [".jpg"] * 5  # no PNG left
    assert not (drive / "proj_depth").exists() and not (drive / "pose_gt").exists()
    assert sorted(p.name for p in (release / "data_depth_annotated").iterdir()) == ["train", "val"]
    assert (release / "test.txt").read_text().splitlines()[0] == f"{_drive('test')} 1 l"


def test_reader_reads_jpeg_and_the_annotated_depth_where_it_unpacks(release):
    dataset = data.KittiRawDataset(release, "test", size=(64, 32))
    assert dataset.sides == ["l"] * 3
    items = [dataset[i] for i in range(len(dataset))]
    for frame, item in zip(range(1, 4), items):
        assert item["name"] == f"{_drive('test')} {frame:010d} l"
        for key, f in (("image_prev", frame - 1), ("image", frame), ("image_next", frame + 1)):
            expected = cv2.resize(_jpeg(release, "test", f), (64, 32), interpolation=cv2.INTER_AREA) / 255.0
            np.testing.assert_allclose(item[key].permute(1, 2, 0).numpy(), expected, atol=1e-6, rtol=1e-6)
        if frame == WITHOUT_DEPTH["test"]:
            assert "distance_gt" not in item and item["depth_gt_full"] is None
            continue
        full = cv2.imread(str(_annotated(release, "test", frame)), cv2.IMREAD_UNCHANGED) / 256.0
        assert item["depth_gt_full"].shape == (1, 48, 96) and item["distance_gt"].shape == (1, 32, 64)
        np.testing.assert_array_equal(item["depth_gt_full"][0].numpy(), full.astype(np.float32))
        nearest = cv2.resize(full, (64, 32), interpolation=cv2.INTER_NEAREST)
        np.testing.assert_array_equal(item["distance_gt"][0].numpy(), nearest.astype(np.float32))
    batch = data.collate(items)
    assert "distance_gt" not in batch  # not every frame has it
    assert [t is None for t in batch["depth_gt_full"]] == [False, True, False]
    alone = data.KittiRawDataset(release, "test", size=(64, 32), neighbours=False)[0]
    assert set(alone) == {"image", "camera", "name", "distance_gt", "depth_gt_full"}
    torch.testing.assert_close(alone["image"], items[0]["image"], atol=0, rtol=0)


def test_the_side_letter_picks_the_camera(release):
    dataset = data.KittiRawDataset(release, "train")
    index = dataset.sides.index("r")
    left, right = dataset[dataset.samples.index((_drive("train"), 2))], dataset[index]
    assert dataset.samples[index] == (_drive("train"), 2) and right["name"].endswith(" 0000000002 r")
    np.testing.assert_allclose(right["image"].permute(1, 2, 0).numpy(), _jpeg(release, "train", 2, "image_03") / 255.0,
                               atol=1e-6, rtol=1e-6)
    assert not np.allclose(right["image"].numpy(), left["image"].numpy())
    calib = data.read_kitti_calibration(release / DATE / "calib_cam_to_cam.txt")
    assert float(right["camera"].K[0, 0, 2]) == pytest.approx(calib["P_rect_03"][2], rel=1e-6)
    assert float(left["camera"].K[0, 0, 2]) == pytest.approx(calib["P_rect_02"][2], rel=1e-6)
    mirrored = cv2.imread(str(_annotated(release, "train", 2, "image_03")), cv2.IMREAD_UNCHANGED) / 256.0
    np.testing.assert_array_equal(right["depth_gt_full"][0].numpy(), mirrored.astype(np.float32))
    np.testing.assert_array_equal(right["depth_gt_full"].flip(-1).numpy(), left["depth_gt_full"].numpy())


def test_the_annotated_depth_is_found_where_it_was_unpacked(release, tmp_path):
    root = tmp_path / "kitti_raw"
    shutil.copytree(release, root, ignore=shutil.ignore_patterns("data_depth_annotated"))
    assert data.KittiRawDataset(root, "val")[0]["depth_gt_full"] is None  # nowhere to be found: no ground truth
    elsewhere = tmp_path / "annotated"
    shutil.copytree(release / "data_depth_annotated", elsewhere)
    assert data.KittiRawDataset(root, "val", depth_root=elsewhere)[0]["depth_gt_full"].shape == (1, 48, 96)
    for part in ("train", "val"):  # unpacked into the raw folder itself
        shutil.copytree(elsewhere / part, root / part)
    assert data.KittiRawDataset(root, "val")[0]["depth_gt_full"].shape == (1, 48, 96)
    with pytest.raises(data.DatasetError, match=r"nowhere: no such annotated-depth folder \(where "
                                                r"data_depth_annotated.zip was unpacked, holding train/ and val/\)"):
        data.KittiRawDataset(root, "val", depth_root=tmp_path / "nowhere")


def test_eigen_benchmark_split_comes_with_the_package(release):
    lines = data.kitti_split_lines("eigen_benchmark")
    assert len(lines) == 652 and len({line.split()[0] for line in lines}) == 28
    assert all(line.endswith(" l") for line in lines)
    assert lines[0] == "2011_09_26/2011_09_26_drive_0002_sync 69 l"
    assert lines[-1] == "2011_10_03/2011_10_03_drive_0047_sync 768 l"
    dataset = data.KittiRawDataset(release, "eigen_benchmark", neighbours=False)
    assert len(dataset) == 652 and dataset.samples[0] == ("2011_09_26/2011_09_26_drive_0002_sync", 69)
    with pytest.raises(ValueError, match="name: expected one of the built-in KITTI splits eigen_benchmark, got 'eig"):
        data.kitti_split_lines("eigen")


def test_split_comments_and_bad_side_letters(release, tmp_path):
    split = tmp_path / "mine.txt"
    split.write_text(f"# the first test frame, both cameras\n{_drive('test')} 1 l\n{_drive('test')} 1 r\n")
    assert data.KittiRawDataset(release, split).sides == ["l", "r"]
    split.write_text(f"{_drive('test')} 1 x\n")
    with pytest.raises(data.DatasetError, match=r"mine.txt:1: expected 'DATE/DRIVE FRAME \[l\|r\]', got"):
        data.KittiRawDataset(release, split)
    with pytest.raises(data.DatasetError, match=r"eigen.txt: no such split file \(built-in splits: eigen_benchmark\)"):
        data.KittiRawDataset(release, "eigen")


def test_a_truncated_jpeg_is_named(release, tmp_path):
    root = tmp_path / "kitti_raw"
    shutil.copytree(release, root)
    path = root / _drive("test") / "image_02" / "data" / "0000000001.jpg"
    path.write_bytes(path.read_bytes()[:-200])
    with pytest.raises(data.DatasetError, match=rf"{path.name}: unreadable or truncated JPEG"):
        data.KittiRawDataset(root, "test")[0]
    with pytest.raises(data.DatasetError, match=r"0000000009.jpg: no such image"):
        data.read_image(path.with_name("0000000009.jpg"))


@pytest.mark.train
def test_train_evaluate_predict_through_the_cli(release, tmp_path, capsys):
    """configs/kitti.yaml on the release: training validates on a split with a frame without depth (it
    is skipped and counted, not a crash), `syndist evaluate --layout kitti` measures by monodepth2's protocol
    (to 1e-6 of the independent re-implementation, on the network's own predictions) and `syndist predict`
    reads the JPEGs."""
    from syndist import cli
    from syndist.checkpoint import load_model

    run = tmp_path / "run"
    assert cli.main(["train", "--config", str(ROOT / "configs" / "kitti.yaml"), "--set", f"data.root={release}",
                     "data.width=64", "data.height=32", "data.batch_size=2", "schedule.max_steps=2",
                     "run.eval_every=1", "run.device=cpu", "run.threads=1", "data.workers=0",
                     "model.use_attention=false", "--out", str(run)]) == 0
    evals = [json.loads(line)["eval"] for line in (run / "log.jsonl").read_text().splitlines() if '"eval"' in line]
    assert evals and all((e["images"], e["skipped"]) == (2, 1) for e in evals)  # val: three frames, one unannotated
    assert all(math.isfinite(e["abs_rel"]) for e in evals)
    checkpoint = run / "checkpoints" / "step_0000002.pt"
    out = tmp_path / "metrics.json"
    capsys.readouterr()
    assert cli.main(["evaluate", "--checkpoint", str(checkpoint), "--data", str(release), "--layout", "kitti",
                     "--split", "test", "--out", str(out)]) == 0
    assert "2 frames measured, 1 without annotated depth skipped" in capsys.readouterr().out
    got = json.loads(out.read_text())["model"]
    assert (got["images"], got["skipped"]) == (2, 1)
    model, _ = load_model(checkpoint)
    dataset = data.KittiRawDataset(release, "test", size=(64, 32), neighbours=False)
    expected = []
    for index, (_, frame) in enumerate(dataset.samples):
        path = _annotated(release, "test", frame)
        if not path.is_file():
            continue
        with torch.no_grad():
            pred = model(dataset[index]["image"][None])["distance"][0, 0].double().numpy()
        expected.append(kitti_reference(pred, cv2.imread(str(path), cv2.IMREAD_UNCHANGED) / 256.0, False))
    mean = np.mean(expected, axis=0)
    np.testing.assert_allclose([got[k] for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")], mean,
                               atol=1e-6, rtol=1e-6)
    resized = tmp_path / "resized.json"  # at the network's resolution, without the crop: other numbers
    assert cli.main(["evaluate", "--checkpoint", str(checkpoint), "--data", str(release), "--layout", "kitti",
                     "--split", "test", "--protocol", "resized", "--batch-size", "1", "--out", str(resized)]) == 0
    other = json.loads(resized.read_text())["model"]
    assert "skipped" not in other and other["abs_rel"] != pytest.approx(got["abs_rel"], rel=1e-3)
    predictions = tmp_path / "predictions"
    images = release / _drive("test") / "image_02" / "data"
    assert cli.main(["predict", "--checkpoint", str(checkpoint), "--input", str(images), "--out",
                     str(predictions), "--max-distance", "80"]) == 0
    written = sorted(p.name for p in predictions.iterdir())
    assert written == sorted(f"{f:010d}_{kind}.png" for f in range(5) for kind in ("distance", "distance_raw"))
    raw = cv2.imread(str(predictions / "0000000001_distance_raw.png"), cv2.IMREAD_UNCHANGED)
    assert raw.shape == (32, 64) and raw.dtype == np.uint16
