"""Tests of syndist.data (appendix B): both readers on data_samples/, every bad input named by its path, the
collate for mixed intrinsics, and odometry against the ground-truth poses."""

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from syndist import data, writers
from syndist.camera import FisheyeCamera

SAMPLES = Path(__file__).resolve().parents[1] / "data_samples"


@pytest.fixture(scope="module")
def tiny(module_tmp) -> Path:
    """A small WoodScape-layout dataset: two drives, two samples each, two cameras, 64×48."""
    out = module_tmp / "woodscape"
    writers.generate_dataset(writers.GenerateConfig(out=out, sequences=2, frames=2, width=64, height=48,
                                                    cameras=("FV", "MVL"), supersample=1, seed=11))
    return out


@pytest.fixture()
def copy(tiny, tmp_path) -> Path:
    target = tmp_path / "copy"
    shutil.copytree(tiny, target)
    return target


def test_woodscape_reader_loads_data_samples_with_its_defaults():
    dataset = data.WoodScapeDataset(SAMPLES / "woodscape")
    assert len(dataset) >= 8
    cameras = {name.split("_")[1] for name in dataset.names}
    assert cameras == set(data.WOODSCAPE_CAMERAS)
    item = dataset[0]
    assert item["image"].shape == (3, 256, 512) and item["image_prev"].shape == (3, 256, 512)
    assert item["semantic"].shape == (256, 512) and item["semantic"].dtype == torch.int64
    assert 0 <= int(item["semantic"].min()) and int(item["semantic"].max()) <= 9
    assert item["distance_gt"].shape == (1, 256, 512) and item["pose_gt"].shape == (4, 4)
    assert isinstance(item["camera"], FisheyeCamera) and item["camera"].width == 512
    assert 0.1 < float(item["displacement"]) < 1.0  # ~30 km/h at 30 Hz
    batch = data.collate([dataset[i] for i in range(4)])
    assert batch["image"].shape == (4, 3, 256, 512) and batch["camera"].batch_size == 4
    for split in ("train", "val"):
        assert len(data.WoodScapeDataset(SAMPLES / "woodscape", split=split)) > 0


def test_data_samples_calibration_is_woodscape_fv_scaled_to_the_written_size():
    """FV's calibration JSON describes the 320×240 image: the real 1280×966 values scaled, k and the x
    offset by sx = 320/1280, the y offset by sy = 240/966, the aspect ratio by sy/sx."""
    root = SAMPLES / "woodscape"
    calibration = json.loads((root / "calibration_data" / "calibration" / "00000_FV.json").read_text())
    intrinsic = calibration["intrinsic"]
    sx, sy = 320 / 1280, 240 / 966
    for key, value in zip(("k1", "k2", "k3", "k4"), (339.749, -31.988, 48.275, -7.201)):
        assert intrinsic[key] == pytest.approx(value * sx, rel=1e-5), key
    assert intrinsic["cx_offset"] == pytest.approx(3.942 * sx, rel=1e-5)
    assert intrinsic["cy_offset"] == pytest.approx(-3.093 * sy, rel=1e-5)
    assert intrinsic["aspect_ratio"] == pytest.approx(sy / sx, rel=1e-5)
    assert (intrinsic["width"], intrinsic["height"]) == (320, 240)
    image = data.read_png(root / "rgb_images" / "00000_FV.png")
    assert image.shape == (240, 320, 3)


def _warp_colour_error(item: dict, T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel |I_t − I_{t−1}(p')| (H·W,) with p' the projection of distance_gt × ray moved by ``T``, and
    whether p' falls inside the image and the lens's field of view."""
    camera = item["camera"]
    H, W = camera.height, camera.width
    points = camera.rays().reshape(1, 3, -1) * item["distance_gt"].reshape(1, 1, -1)
    pixels, valid = camera.project(T[:3, :3] @ points + T[:3, 3:])
    u, v = pixels[0]
    inside = valid[0] & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    grid = torch.stack([2 * u / (W - 1) - 1, 2 * v / (H - 1) - 1], -1).reshape(1, H, W, 2)
    warped = torch.nn.functional.grid_sample(item["image_prev"][None], grid, align_corners=True)
    return (warped[0] - item["image"]).abs().mean(0).reshape(-1), inside


def test_data_samples_on_disk_agree_with_themselves():
    """The written files alone, through the camera model: back-project ``distance_gt`` with the calibration,
    move by ``pose_gt``, project, and the previous image has the current colour on static pixels (8-bit
    PNGs; occlusions not removed). Without the motion (identity pose) the error is several times larger."""
    dataset = data.WoodScapeDataset(SAMPLES / "woodscape", crop=False, size=None)
    for index in range(len(dataset)):
        item = dataset[index]
        error, inside = _warp_colour_error(item, item["pose_gt"])
        error_still, _ = _warp_colour_error(item, torch.eye(4))
        judged = inside & (item["distance_gt"].reshape(-1) > 0) & ~item["moving"].reshape(-1)
        assert judged.float().mean() > 0.6, item["name"]
        assert error[judged].mean() < 0.015, item["name"]
        assert error[judged].mean() < 0.4 * error_still[judged].mean(), item["name"]


def test_kitti_reader_loads_data_samples_with_its_defaults():
    dataset = data.KittiRawDataset(SAMPLES / "kitti")
    assert len(dataset) >= 2
    item = dataset[0]
    for key in ("image", "image_prev", "image_next"):
        assert item[key].shape[0] == 3
    assert item["distance_gt"].shape[1:] == item["image"].shape[1:]
    assert item["camera"].range_kind == "depth"
    assert 0.1 < float(item["displacement"]) < 1.0 and 0.1 < float(item["displacement_next"]) < 1.0
    assert len(data.KittiRawDataset(SAMPLES / "kitti", split="train")) == len(dataset)


def test_distance_gt_is_the_rendered_range_and_the_crop_follows_the_camera(tiny):
    """distance_gt round-trips the renderer's range to 1/512 m, and the reader's crop keeps pixels and
    intrinsics together: a point projects to the same place through the cropped camera and the crop."""
    full = data.WoodScapeDataset(tiny, crop=False, size=None)
    cropped = data.WoodScapeDataset(tiny, crop={"FV": (128, 96, 1152, 870), "MVL": (0, 0, 1280, 966)}, size=None)
    index = full.names.index("00000_FV")
    a, b = full[index], cropped[cropped.names.index("00000_FV")]
    left, top = round(128 * 64 / 1280), round(96 * 48 / 966)
    assert torch.equal(b["image"], a["image"][:, top:top + b["image"].shape[1], left:left + b["image"].shape[2]])
    points = torch.tensor([[[2.0, -1.0, 0.5], [0.3, 0.2, 1.0], [5.0, 1.0, 3.0]]]).transpose(1, 2)
    pa, _ = a["camera"].project(points)
    pb, _ = b["camera"].project(points)
    assert torch.allclose(pb, pa - torch.tensor([[[left], [top]]], dtype=torch.float32), atol=1e-4)
    # round trip of the encoding
    world_range = torch.tensor([[[0.0, 1.0 / 256, 12.3456, 255.9]]])
    assert torch.allclose(data.decode_range(writers.encode_range(world_range)), world_range, atol=1 / 512)
    assert writers.encode_range(torch.tensor([[[300.0]]]))[0, 0] == 0  # does not fit: no value


def test_displacement_from_speed_agrees_with_pose_gt(tiny):
    """Odometry (speed × Δt from the vehicle files) is the length of the ground-truth translation."""
    dataset = data.WoodScapeDataset(tiny, size=None)
    straight = 0
    for i in range(len(dataset)):
        item = dataset[i]
        travelled = float(item["pose_gt"][:3, 3].norm())
        rotation = item["pose_gt"][:3, :3]
        if torch.allclose(rotation, torch.eye(3), atol=1e-6):  # straight driving
            assert abs(float(item["displacement"]) - travelled) < 0.01 * travelled
            straight += 1
    assert straight >= len(dataset) // 2  # the comparison did run


def test_collate_batches_cameras_with_different_intrinsics(tiny):
    dataset = data.WoodScapeDataset(tiny, size=(64, 32))
    fv = dataset[dataset.names.index("00000_FV")]
    mvl = dataset[dataset.names.index("00000_MVL")]
    batch = data.collate([fv, mvl])
    assert batch["camera"].batch_size == 2
    assert not torch.equal(batch["camera"].k[0], batch["camera"].k[1])
    assert torch.equal(batch["camera"].k[1], mvl["camera"].k[0])
    assert batch["name"] == ["00000_FV", "00000_MVL"]
    with pytest.raises(ValueError, match="^items: expected at least one item, got an empty list$"):
        data.collate([])


# -- bad input: every error names the path ---------------------------------------------------------------
def _first(root: Path) -> str:
    return sorted(p.stem for p in (root / "rgb_images").glob("*.png"))[0]


def test_missing_calibration_is_named(copy):
    name = _first(copy)
    path = copy / "calibration_data" / "calibration" / f"{name}.json"
    path.unlink()
    dataset = data.WoodScapeDataset(copy)
    with pytest.raises(data.DatasetError, match=f"^{re.escape(str(path))}: missing calibration file$"):
        dataset[dataset.names.index(name)]
    assert name not in data.WoodScapeDataset(copy, skip_missing=True).names
    other = next(n for n in dataset.names if n != name)  # a sample with its calibration
    vehicle = copy / "vehicle_data" / "previous_images" / f"{other}.json"
    vehicle.unlink()
    with pytest.raises(data.DatasetError, match=f"^{re.escape(str(vehicle))}: missing vehicle data file$"):
        dataset[dataset.names.index(other)]


def test_missing_vehicle_file_is_named(copy):
    name = _first(copy)
    path = copy / "vehicle_data" / "previous_images" / f"{name}.json"
    path.unlink()
    dataset = data.WoodScapeDataset(copy)
    with pytest.raises(data.DatasetError, match=f"^{re.escape(str(path))}: missing vehicle data file$"):
        dataset[dataset.names.index(name)]


def test_vehicle_file_with_a_missing_field_is_named(copy):
    name = _first(copy)
    path = copy / "vehicle_data" / "rgb_images" / f"{name}.json"
    path.write_text(json.dumps({"timestamp": "1600000000000000"}))
    dataset = data.WoodScapeDataset(copy)
    with pytest.raises(data.DatasetError, match=f"^{re.escape(str(path))}: vehicle data: missing field 'ego_speed'$"):
        dataset[dataset.names.index(name)]


def test_truncated_and_unreadable_pngs_are_named(copy):
    name = _first(copy)
    path = copy / "rgb_images" / f"{name}.png"
    content = path.read_bytes()
    path.write_bytes(content[: len(content) // 2])
    dataset = data.WoodScapeDataset(copy)
    with pytest.raises(data.DatasetError, match=rf"{path}: unreadable or truncated"):
        dataset[dataset.names.index(name)]
    path.write_bytes(b"not a png at all")
    with pytest.raises(data.DatasetError, match=rf"{path}: unreadable or truncated"):
        dataset[dataset.names.index(name)]


def test_image_size_disagreeing_with_calibration_is_named(copy):
    name = _first(copy)
    path = copy / "calibration_data" / "calibration" / f"{name}.json"
    calibration = json.loads(path.read_text())
    calibration["intrinsic"]["width"], calibration["intrinsic"]["height"] = 1280.0, 966.0
    path.write_text(json.dumps(calibration))
    dataset = data.WoodScapeDataset(copy)
    with pytest.raises(data.DatasetError, match=rf"rgb_images/{name}.png: image is 64×48, but its calibration "
                                                rf"{re.escape(str(path))} says 1280×966$"):
        dataset[dataset.names.index(name)]


def test_empty_split_and_missing_folders_are_named(copy, tmp_path):
    (copy / "empty.txt").write_text("\n")
    empty = re.escape(str(copy / "empty.txt"))
    with pytest.raises(data.DatasetError, match=rf"^{empty}: no samples \(cameras FV, MVL, MVR, RV\)$"):
        data.WoodScapeDataset(copy, split="empty")
    with pytest.raises(data.DatasetError, match="no such split file"):
        data.WoodScapeDataset(copy, split="nonexistent")
    with pytest.raises(data.DatasetError, match="no such dataset folder"):
        data.WoodScapeDataset(tmp_path / "nowhere")
    (copy / "bad.txt").write_text("00000_FV.png\nnot-a-name\n")
    with pytest.raises(data.DatasetError, match=rf"^{re.escape(str(copy / 'bad.txt'))}:2: expected a name like "
                                                r"00012_FV.png, got 'not-a-name'$"):
        data.WoodScapeDataset(copy, split="bad")
    with pytest.raises(ValueError, match=r"^cameras: expected some of FV, MVL, MVR, RV, got \['XV'\]$"):
        data.WoodScapeDataset(copy, cameras=("XV",))
    with pytest.raises(ValueError, match=r"^size: expected \(width, height\) > 0, got \(0, 32\)$"):
        data.WoodScapeDataset(copy, size=(0, 32))
    (tmp_path / "bare").mkdir()  # a folder, but without the layout's rgb_images
    with pytest.raises(data.DatasetError, match=f"^{re.escape(str(tmp_path / 'bare' / 'rgb_images'))}: no such folder"):
        data.WoodScapeDataset(tmp_path / "bare")


def test_kitti_bad_inputs_are_named(tmp_path):
    root = tmp_path / "kitti"
    shutil.copytree(SAMPLES / "kitti", root)
    dataset = data.KittiRawDataset(root)
    drive, frame = dataset.samples[0]
    oxts = root / drive / "oxts" / "data" / f"{frame:010d}.txt"
    oxts.write_text(" ".join(oxts.read_text().split()[:5]) + "\n")
    with pytest.raises(data.DatasetError, match=rf"{oxts}: expected 30 OXTS values, got 5 \(missing field 'yaw'\)"):
        dataset[0]
    calib = root / drive.split("/")[0] / "calib_cam_to_cam.txt"
    calib.write_text("corner_dist: 9.950000e-02\n")
    with pytest.raises(data.DatasetError, match=rf"{calib}: missing or malformed P_rect_02"):
        dataset[0]
    calib.unlink()
    with pytest.raises(data.DatasetError, match=rf"{calib}: missing calibration file"):
        dataset[0]
    (root / "empty.txt").write_text("")
    with pytest.raises(data.DatasetError, match=rf"^{re.escape(str(root / 'empty.txt'))}: no samples \(frames with a "
                                                r"previous and a next image\)$"):
        data.KittiRawDataset(root, split="empty")


def test_kitti_displacement_agrees_with_pose_gt(tmp_path):
    out = writers.generate_dataset(writers.GenerateConfig(out=tmp_path / "k", layout="kitti", sequences=1, frames=3,
                                                          width=64, height=24, supersample=1, seed=2))
    dataset = data.KittiRawDataset(out, split="train")
    assert len(dataset) == 3
    for i in range(len(dataset)):
        item = dataset[i]
        travelled = float(item["pose_gt"][:3, 3].norm())
        assert abs(float(item["displacement"]) - travelled) < 0.01 * travelled
        assert (item["distance_gt"] > 0).float().mean() > 0.3  # sky and > 256 m are 0


# -- bad input: the branches above leave out ---------------------------------------------------------------------
def _item(root: Path, name: str) -> dict:
    dataset = data.WoodScapeDataset(root)
    return dataset[dataset.names.index(name)]


@pytest.mark.parametrize("content, message", [
    ("{not json", r"calibration file is not valid JSON"),
    ("[1, 2, 3]", r"calibration file: expected a JSON object, got list"),
    (b"\xff\xfe\x00", r"calibration file is not valid JSON"),
])
def test_calibration_that_is_not_a_json_object_is_named(copy, content, message):
    name = _first(copy)
    path = copy / "calibration_data" / "calibration" / f"{name}.json"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(data.DatasetError, match=rf"{path}: {message}"):
        _item(copy, name)


def test_calibration_with_a_bad_value_is_named_with_file_and_key(copy):
    name = _first(copy)
    path = copy / "calibration_data" / "calibration" / f"{name}.json"
    calibration = json.loads(path.read_text())
    calibration["intrinsic"]["k1"] = float("nan")  # json writes NaN, which Python's json reads back
    path.write_text(json.dumps(calibration))
    with pytest.raises(data.DatasetError, match=rf"{path}.*intrinsic.k1: expected finite values, got nan"):
        _item(copy, name)


@pytest.mark.parametrize("field, value, message", [
    ("ego_speed", "fast", r"field 'ego_speed' is not a number: 'fast'"),
    ("ego_speed", None, r"field 'ego_speed' is not a number: None"),
    ("ego_speed", "nan", r"field 'ego_speed' is not finite: 'nan'"),
    ("timestamp", "inf", r"field 'timestamp' is not finite: 'inf'"),
])
def test_vehicle_fields_that_are_not_finite_numbers_are_named(copy, field, value, message):
    name = _first(copy)
    path = copy / "vehicle_data" / "previous_images" / f"{name}.json"
    vehicle = json.loads(path.read_text())
    vehicle[field] = value
    path.write_text(json.dumps(vehicle))
    with pytest.raises(data.DatasetError, match=rf"{path}: vehicle data: {message}"):
        _item(copy, name)


def test_vehicle_file_that_is_not_an_object_is_named(copy):
    name = _first(copy)
    path = copy / "vehicle_data" / "rgb_images" / f"{name}.json"
    path.write_text('"1600000000000000"')
    with pytest.raises(data.DatasetError, match=rf"{path}: vehicle data file: expected a JSON object, got str"):
        _item(copy, name)


def test_label_image_with_colour_channels_is_named(copy):
    name = _first(copy)
    path = copy / "semantic_annotations" / "gtLabels" / f"{name}.png"
    labels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(path), np.stack([labels] * 3, axis=-1))
    with pytest.raises(data.DatasetError, match=rf"{path}: expected a single-channel label image, got 3 channels"):
        _item(copy, name)


@pytest.mark.parametrize("folder", ["distance_gt", "motion_annotations/gtLabels"])
def test_optional_maps_of_the_wrong_size_are_named(copy, folder):
    name = _first(copy)
    path = copy / folder / f"{name}.png"
    cv2.imwrite(str(path), np.zeros((10, 12), np.uint16 if folder == "distance_gt" else np.uint8))
    with pytest.raises(data.DatasetError, match=rf"{path}: expected a 64×48 single-channel image, got 12×10"):
        _item(copy, name)


@pytest.mark.parametrize("pose", [
    {"T_prev_from_current": [[1.0, 0.0], [0.0, 1.0]]},  # 2×2
    {"T_prev_from_current": [[1.0, 0.0, 0.0, float("nan")]] + [[0.0, 1.0, 0.0, 0.0]] * 3},  # NaN
    {"T_prev_from_current": "identity"},
    {"T_prev_from_current": [[1, 2, 3], [4, 5]]},  # ragged
    {"pose": [[1.0] * 4] * 4},  # the key is missing
])
def test_malformed_pose_gt_is_named(copy, pose):
    name = _first(copy)
    path = copy / "pose_gt" / f"{name}.json"
    path.write_text(json.dumps(pose))
    with pytest.raises(data.DatasetError, match=rf"{path}: T_prev_from_current: expected a 4×4 list of numbers"):
        _item(copy, name)


def test_collate_rejects_an_empty_list_and_mixed_shapes(tiny):
    with pytest.raises(ValueError, match=r"^items: expected at least one item, got an empty list$"):
        data.collate([])
    small = data.WoodScapeDataset(tiny, size=(32, 16))[0]
    large = data.WoodScapeDataset(tiny, size=(64, 32))[0]
    shapes = r"\[\(3, 16, 32\), \(3, 32, 64\)\]"
    named = r"\(00000_FV is \(3, 16, 32\), 00000_FV is \(3, 32, 64\)\)"
    with pytest.raises(ValueError, match=rf"^image: expected one shape in the batch, got {shapes} {named}$"):
        data.collate([small, large])
    with pytest.raises(ValueError, match=r"\(item 0 is \(1,\), item 1 is \(2,\)\)$"):
        data.collate([{"x": torch.zeros(1)}, {"x": torch.zeros(2)}])
    items = [small, data.WoodScapeDataset(tiny, size=(32, 16))[1]]
    del items[1]["distance_gt"]  # a key missing from one item is dropped, not an error
    assert "distance_gt" not in data.collate(items) and data.collate(items)["image"].shape == (2, 3, 16, 32)


@pytest.fixture()
def kitti(tmp_path) -> tuple[Path, data.KittiRawDataset, str, int]:
    root = tmp_path / "kitti"
    shutil.copytree(SAMPLES / "kitti", root)
    dataset = data.KittiRawDataset(root)
    drive, frame = dataset.samples[0]
    return root, dataset, drive, frame


def test_kitti_calibration_without_a_size_is_named(kitti):
    root, dataset, drive, _ = kitti
    calib = root / drive.split("/")[0] / "calib_cam_to_cam.txt"
    calib.write_text("\n".join(line for line in calib.read_text().splitlines() if not line.startswith("S_rect_02")))
    with pytest.raises(data.DatasetError, match=rf"{calib}: missing or malformed S_rect_02"):
        dataset[0]


def test_kitti_image_of_the_wrong_size_is_named(kitti):
    root, dataset, drive, frame = kitti
    path = root / drive / "image_02" / "data" / f"{frame:010d}.png"
    cv2.imwrite(str(path), np.zeros((20, 30, 3), np.uint8))
    with pytest.raises(data.DatasetError, match=rf"^{re.escape(str(path))}: image is 30×20, but .*calib_cam_to_cam.txt "
                                                r"\(S_rect_02\) says \d+×\d+$"):
        dataset[0]


def test_kitti_depth_of_the_wrong_size_is_named(kitti):
    root, dataset, drive, frame = kitti
    path = root / drive / "proj_depth" / "groundtruth" / "image_02" / f"{frame:010d}.png"
    cv2.imwrite(str(path), np.zeros((20, 30), np.uint16))
    with pytest.raises(data.DatasetError, match=rf"{path}: expected a 416×128 depth map, got 30×20"):
        dataset[0]


def test_kitti_oxts_problems_are_named(kitti):
    root, dataset, drive, frame = kitti
    oxts = root / drive / "oxts" / "data" / f"{frame:010d}.txt"
    values = oxts.read_text().split()
    values[8] = "fast"
    oxts.write_text(" ".join(values) + "\n")
    with pytest.raises(data.DatasetError, match=rf"{oxts}: field 'vf' is not a number: 'fast'"):
        dataset[0]
    oxts.unlink()
    with pytest.raises(data.DatasetError, match=rf"{oxts}: missing OXTS \(vehicle\) file"):
        dataset[0]


def test_kitti_timestamp_problems_are_named(kitti):
    root, dataset, drive, frame = kitti
    stamps = root / drive / "oxts" / "timestamps.txt"
    lines = stamps.read_text().splitlines()
    stamps.write_text("\n".join(lines[:frame]) + "\n")  # too short for frame + 1
    with pytest.raises(data.DatasetError, match=rf"{stamps}: {frame} timestamps, frame {frame + 1} needs one"):
        dataset[0]
    lines[frame] = "yesterday"
    stamps.write_text("\n".join(lines) + "\n")
    with pytest.raises(data.DatasetError, match=rf"{stamps}:{frame + 1}: expected a timestamp like"):
        dataset[0]
    stamps.unlink()
    with pytest.raises(data.DatasetError, match=rf"{stamps}: missing OXTS timestamps file"):
        dataset[0]


def test_kitti_split_problems_are_named(kitti, tmp_path):
    root, _, drive, _ = kitti
    (root / "bad.txt").write_text(f"{drive} 1 l\n{drive} one l\n")
    with pytest.raises(data.DatasetError, match=r"bad.txt:2: expected 'DATE/DRIVE FRAME \[l\|r\]'"):
        data.KittiRawDataset(root, split="bad")
    with pytest.raises(data.DatasetError, match="no such split file"):
        data.KittiRawDataset(root, split="nonexistent")
    with pytest.raises(data.DatasetError, match="no such dataset folder"):
        data.KittiRawDataset(tmp_path / "nowhere")
    (root / "missing.txt").write_text(f"{drive} 1 l\n{drive} 99 l\n")
    assert data.KittiRawDataset(root, split="missing", skip_missing=True).samples == [(drive, 1)]


def test_kitti_pose_gt_is_validated(kitti):
    root, dataset, drive, frame = kitti
    path = root / drive / "pose_gt" / f"{frame:010d}.json"
    path.write_text(json.dumps({"T_prev_from_current": [[0.0] * 3] * 4}))
    with pytest.raises(data.DatasetError, match=rf"{path}: T_prev_from_current: expected a 4×4 list"):
        dataset[0]


def test_image_crop_is_the_runs_box_scaled_to_the_image():
    """The box of the image's camera and frame id (the second car's from frame 6054, the first car's for the
    synthetic world), scaled from 1280×966; none for KITTI or without cropping."""
    assert data.image_crop("06054_RV", 1280, 966, True, "woodscape") == (285, 187, 715, 385)  # the second car's
    assert data.image_crop("06054_RV.png", 1280, 966, True, "synthetic") == (186, 203, 919, 427)  # the first car's
    assert data.image_crop("00012_FV", 640, 483, True, "woodscape") == (57, 55, 531, 250)  # half of 114, 110, …
    assert data.image_crop("00012_FV", 640, 483, {"RV": (0, 0, 640, 483)}, "woodscape") is None  # no FV box
    assert data.image_crop("00012_RV", 640, 483, {"RV": (0, 0, 640, 484)}, "woodscape") == (0, 0, 320, 242)
    assert data.image_crop("00012_FV", 640, 483, False, "woodscape") is None
    assert data.image_crop("0000000012", 640, 192, True, "kitti") is None
