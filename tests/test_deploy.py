"""syndist.deploy: a synthetic recording imported and read back, point clouds against the world's geometry, ONNX."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from syndist.camera import write_opencv_fisheye
from syndist.data import WoodScapeDataset
from syndist.deploy import RecordingError, import_recording, read_speed_log, still_looking_pairs
from syndist.scenes import FRAME_INTERVAL, World, render, woodscape_camera

SIZE = (128, 96)
FRAMES = 7
STILL = 3  # frames 0..2 rendered at one instant: the car stands


@pytest.fixture(scope="module")
def recording(module_tmp):
    """A synthetic drive written as an mp4, an OpenCV calibration (converted from the synthetic camera) and a
    speed log; the world and the renders are kept for comparison."""
    root = module_tmp / "recording"
    root.mkdir()
    camera = woodscape_camera("FV", *SIZE)
    K, D, report = camera.to_opencv_fisheye()
    assert report.ok
    write_opencv_fisheye(root / "calibration.yaml", K, D, *SIZE)
    world = World.generate(seed=1, duration=1.5, speed_kmh=25.0)
    times = [0.4 + max(0, i - STILL + 1) * FRAME_INTERVAL for i in range(FRAMES)]
    writer = cv2.VideoWriter(str(root / "drive.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, SIZE)
    assert writer.isOpened(), "OpenCV has no mp4v encoder"
    renders = [render(world, camera, t, supersample=1) for t in times]
    frames = []
    for r in renders:
        rgb = (r.image[0].permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
        frames.append(np.ascontiguousarray(rgb[..., ::-1]))
        writer.write(frames[-1])
    writer.release()
    rows = [f"{i / 30:.6f},{0.0 if i < STILL else 25.0}" for i in range(FRAMES)]
    (root / "speed.csv").write_text("time_s,speed_kmh\n" + "\n".join(rows) + "\n", encoding="utf-8")
    return {"root": root, "world": world, "times": times, "renders": renders, "frames": frames, "camera": camera}


def test_import_video_reads_back_with_woodscape_dataset(recording, tmp_path):
    root = recording["root"]
    summary = import_recording(tmp_path / "out", root / "calibration.yaml", video=root / "drive.mp4",
                               speed=root / "speed.csv", progress=False)
    assert (summary.frames, summary.standing, summary.samples) == (FRAMES, STILL - 1, FRAMES - STILL)
    dataset = WoodScapeDataset(tmp_path / "out", split="train", cameras=("FV",), size=None, crop=False)
    assert len(dataset) == FRAMES - STILL
    world, times = recording["world"], recording["times"]
    for n, item in enumerate(dataset):
        frame = STILL + n
        assert item["image"].shape == (3, SIZE[1], SIZE[0])
        # mp4v is lossy: the decoded frame is close to the rendered one, not equal
        assert float((item["image"] - recording["renders"][frame].image[0]).abs().mean()) < 0.03
        assert float((item["image_prev"] - recording["renders"][frame - 1].image[0]).abs().mean()) < 0.03
        if frame > STILL:  # both speeds measured at 25 km/h: the displacement is the world's
            driven = float(world.arc_length(times[frame]) - world.arc_length(times[frame - 1]))
            assert float(item["displacement"]) == pytest.approx(driven, abs=1e-5)
        # the camera read back is the synthetic one, to the lens fit
        pixels = recording["camera"].pixel_grid()
        rays = recording["camera"].unproject(pixels)
        again, _ = item["camera"].project(rays)
        assert float((again - pixels).norm(dim=1).max()) < 0.5


def test_import_frames_folder_without_speed_warns_and_keeps_every_nth(recording, tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(recording["frames"]):
        cv2.imwrite(str(folder / f"frame_{i:04d}.png"), frame)
    with pytest.warns(UserWarning) as caught:
        summary = import_recording(tmp_path / "out", recording["root"] / "calibration.yaml", frames=folder,
                                   every=2, fps=30.0, progress=False)
    assert summary.samples == len(range(2, FRAMES, 2)) and not summary.metric_scale
    messages = [str(w.message) for w in caught]
    assert any("median scaling" in m for m in messages)
    # pairs (1, 2), (3, 4), (5, 6): the first is of the still frames 0-2
    assert summary.still_looking == ("00000_FV",) and any("1 of 3 pairs hardly differ" in m for m in messages)
    item = WoodScapeDataset(tmp_path / "out", cameras=("FV",), size=None, crop=False)[0]
    assert torch.equal((item["image"] * 255).round().to(torch.uint8),
                       torch.from_numpy(recording["frames"][2][..., ::-1].copy()).permute(2, 0, 1))


def test_cli_import(recording, tmp_path):
    root = recording["root"]
    result = subprocess.run([sys.executable, "-m", "syndist.cli", "import", "--video", str(root / "drive.mp4"),
                             "--calibration", str(root / "calibration.yaml"), "--speed", str(root / "speed.csv"),
                             "--out", str(tmp_path / "out")], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert f"wrote {FRAMES - STILL} samples" in result.stdout
    assert (tmp_path / "out" / "rgb_images" / "00000_FV.png").is_file()


def test_unreadable_video_is_named(recording, tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"not a video" * 50)
    with pytest.raises(RecordingError, match=r"broken.mp4: unreadable video"):
        import_recording(tmp_path / "out", recording["root"] / "calibration.yaml", video=bad, progress=False)


def test_calibration_with_wrong_coefficient_count_is_named(recording, tmp_path):
    path = tmp_path / "five.yaml"
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", SIZE[0])
    storage.write("image_height", SIZE[1])
    storage.write("K", np.array([[40.0, 0, 63.5], [0, 40.0, 47.5], [0, 0, 1]]))
    storage.write("D", np.zeros((1, 5)))
    storage.release()
    with pytest.raises(ValueError, match=r"five.yaml: D: expected the 4 coefficients .* got 5"):
        import_recording(tmp_path / "out", path, video=recording["root"] / "drive.mp4", progress=False)


@pytest.mark.parametrize("rows, message", [
    (["0.0,10", "0.1,10", "0.1,10"], r"speed.csv:4: time_s 0.1 is not after"),
    (["0.0,10", "0.2,10", "0.1,10"], r"speed.csv:4: time_s 0.1 is not after"),
    (["0.0,10", "0.1,10", "0.3,-5"], r"speed.csv:4: "),
    (["0.0,10", "0.1,10", "2.0,10"], r"speed.csv:4: a gap of 1.900 s"),
    (["0.0,10", "0.1,fast"], r"speed.csv:3: expected numbers"),
])
def test_bad_speed_files_name_file_and_line(tmp_path, rows, message):
    path = tmp_path / "speed.csv"
    path.write_text("time_s,speed_kmh\n" + "\n".join(rows) + "\n", encoding="utf-8")
    with pytest.raises(RecordingError, match=message):
        read_speed_log(path)


def test_speed_log_too_short_for_the_video(recording, tmp_path):
    path = tmp_path / "short.csv"
    path.write_text("time_s,speed_mps\n0.0,7\n0.05,7\n", encoding="utf-8")
    with pytest.raises(RecordingError, match=r"short.csv: the log covers 0.000 s to 0.050 s"):
        import_recording(tmp_path / "out", recording["root"] / "calibration.yaml",
                         video=recording["root"] / "drive.mp4", speed=path, progress=False)


def test_frames_of_different_sizes_are_named(recording, tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), recording["frames"][0])
    cv2.imwrite(str(folder / "b.png"), cv2.resize(recording["frames"][1], (64, 48)))
    with pytest.raises(RecordingError, match=r"b.png: frame is 64×48, but the calibration .* is for 128×96"):
        with pytest.warns(UserWarning, match="no speed log"):
            import_recording(tmp_path / "out", recording["root"] / "calibration.yaml", frames=folder, fps=30.0,
                             progress=False)


def test_speed_log_interpolates(tmp_path):
    path = tmp_path / "speed.csv"
    path.write_text("time_s, speed_mps\n0.0,1.0\n0.2,3.0\n", encoding="utf-8")
    log = read_speed_log(path)
    np.testing.assert_allclose(log.at(np.array([0.1]), path), [2.0 * 3.6], rtol=1e-12, atol=0)
    assert math.isclose(float(log.speed_kmh[0]), 3.6)


# -- point clouds ---------------------------------------------------------------------------------------------
def test_ground_truth_point_cloud_matches_the_world(recording):
    """Road points lie on the vehicle frame's ground plane z = 0 (the street is flat), and every point, taken
    to the world frame, is where the ray cast from the camera's world position hit (its distance)."""
    from syndist.deploy import point_cloud
    from syndist.scenes import LANEMARKS, ROAD

    camera, frame, t = recording["camera"], recording["renders"][-1], recording["times"][-1]
    points, colours, valid = point_cloud(frame.range_map, camera, frame.image, frame="vehicle")
    road = valid[0] & ((frame.semantic[0] == ROAD) | (frame.semantic[0] == LANEMARKS)).reshape(-1)
    assert int(road.sum()) > 1000
    assert float(points[0, 2, road].abs().max()) < 1e-3  # metres
    # the camera frame and the vehicle frame differ by the extrinsic only: same distances from the camera centre
    in_camera, _, _ = point_cloud(frame.range_map, camera, frame="camera")
    centre = camera.extrinsic[0, :3, 3:]
    torch.testing.assert_close((points[0] - centre).norm(dim=0)[valid[0]], in_camera[0].norm(dim=0)[valid[0]],
                               atol=1e-4, rtol=1e-5)
    # through the world: the vehicle's pose at t puts road points on the world's ground plane too
    world = recording["world"].world_from_vehicle(t).float()
    in_world = world[:3, :3] @ points[0] + world[:3, 3:]
    assert float(in_world[2, road].abs().max()) < 1e-3
    assert torch.equal(colours[0], frame.image[0].reshape(3, -1))


def test_point_cloud_of_a_pinhole_camera_uses_depth():
    from syndist.camera import PinholeCamera
    from syndist.deploy import point_cloud

    camera = PinholeCamera(50.0, 50.0, 15.5, 11.5, 32, 24)
    depth = torch.full((1, 1, 24, 32), 4.0)
    points, _, valid = point_cloud(depth, camera)
    assert bool(valid.all())
    torch.testing.assert_close(points[0, 2], torch.full((32 * 24,), 4.0), atol=0, rtol=0)
    u = torch.arange(32.0).repeat(24)
    torch.testing.assert_close(points[0, 0], (u - 15.5) / 50.0 * 4.0, atol=1e-6, rtol=0)


def test_write_ply_reads_back(tmp_path):
    from syndist.deploy import write_ply

    generator = torch.Generator().manual_seed(0)
    points = torch.randn(3, 50, generator=generator)
    colours = torch.rand(3, 50, generator=generator)
    path = write_ply(tmp_path / "cloud.ply", points, colours)
    data = path.read_bytes()
    header, body = data.split(b"end_header\n", 1)
    lines = header.decode("ascii").splitlines()
    assert lines[0] == "ply" and "format binary_little_endian 1.0" in lines and "element vertex 50" in lines
    vertices = np.frombuffer(body, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"),
                                          ("b", "u1")])
    np.testing.assert_allclose(np.stack([vertices["x"], vertices["y"], vertices["z"]]), points.numpy(), rtol=0, atol=0)
    np.testing.assert_array_equal(vertices["g"], np.round(colours[1].numpy() * 255).astype(np.uint8))


# -- ONNX -----------------------------------------------------------------------------------------------------
def test_shifted_pac_matches_the_unfold_reference():
    from syndist.deploy import pixel_adaptive_conv2d_shifted
    from syndist.models.pac import pixel_adaptive_conv2d_reference

    generator = torch.Generator().manual_seed(0)
    x, guide = torch.randn(2, 5, 9, 11, generator=generator), torch.randn(2, 4, 9, 11, generator=generator)
    for k in (1, 3, 5):
        weight, bias = torch.randn(6, 5, k, k, generator=generator), torch.randn(6, generator=generator)
        for b in (bias, None):
            torch.testing.assert_close(pixel_adaptive_conv2d_shifted(x, guide, weight, b, 0.7),
                                       pixel_adaptive_conv2d_reference(x, guide, weight, b, 0.7),
                                       atol=1e-5, rtol=1e-5)


def test_exportable_layers_give_the_same_values_and_are_undone():
    from syndist.deploy import exportable_layers
    from syndist.models.attention import LocalSelfAttention
    from syndist.models.syndistnet import SynDistNet

    torch.manual_seed(0)
    model = SynDistNet().eval()
    image = torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        fast = model(image)
        with exportable_layers(model):
            attention = next(m for m in model.modules() if isinstance(m, LocalSelfAttention))
            assert attention.forward == attention.forward_unfold
            reference = model(image)
        assert "forward" not in vars(attention)
    torch.testing.assert_close(reference["distance"], fast["distance"], atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(reference["semantic"], fast["semantic"], atol=1e-4, rtol=1e-5)


def test_onnx_export_runs_in_onnxruntime_to_the_same_outputs(tmp_path):
    pytest.importorskip("onnxscript", reason="the ONNX exporter needs onnxscript (pip install 'syndist[onnx]')")
    ort = pytest.importorskip("onnxruntime", reason="needs onnxruntime (pip install 'syndist[onnx]')")
    from syndist.deploy import export_onnx
    from syndist.models.syndistnet import SynDistNet

    torch.manual_seed(0)
    model = SynDistNet()
    torch.save(model.state_dict(), tmp_path / "weights.pt")
    result = subprocess.run([sys.executable, "-m", "syndist.cli", "export-onnx", "--checkpoint",
                             str(tmp_path / "weights.pt"), "--out", str(tmp_path / "cli.onnx"), "--size", "96x64"],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    path = export_onnx(model, tmp_path / "model.onnx", width=96, height=64)
    assert model.training  # the mode it had
    model.eval()
    image = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        expected = model(image[:1])
    for onnx_file in (path, tmp_path / "cli.onnx"):
        session = ort.InferenceSession(str(onnx_file), providers=["CPUExecutionProvider"])
        assert [o.name for o in session.get_outputs()] == ["distance", "semantic"]
        distance, semantic = session.run(None, {"image": image[:1].numpy()})
        # float32 rounding through another runtime's kernels: micrometres on distances of up to 100 m
        np.testing.assert_allclose(distance, expected["distance"].numpy(), atol=1e-4, rtol=1e-5)
        np.testing.assert_allclose(semantic, expected["semantic"].numpy(), atol=1e-4, rtol=1e-5)


def test_export_onnx_rejects_sizes_off_the_stride(tmp_path):
    from syndist.deploy import export_onnx
    from syndist.models.syndistnet import SynDistNet

    with pytest.raises(ValueError, match="width: expected a multiple of 32"):
        export_onnx(SynDistNet(), tmp_path / "m.onnx", width=100, height=64)


@pytest.mark.parametrize("command", ["import", "export-onnx"])
def test_new_commands_have_help(command):
    result = subprocess.run([sys.executable, "-m", "syndist.cli", command, "--help"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"usage: syndist {command}")


def test_import_without_speed_lists_the_pairs_that_look_still(recording, tmp_path):
    """Without a speed log the standing pairs cannot be skipped for sure: the pairs whose images hardly differ
    (frames 0-2 of the recording are one instant) are listed in import.json, with a warning; the moving
    ones are not."""
    with pytest.warns(UserWarning) as caught:
        summary = import_recording(tmp_path / "out", recording["root"] / "calibration.yaml",
                                   video=recording["root"] / "drive.mp4", progress=False)
    assert summary.samples == FRAMES - 1
    assert summary.still_looking == tuple(f"{n:05d}_FV" for n in range(STILL - 1))  # pairs (0, 1) and (1, 2)
    assert any("2 of 6 pairs hardly differ" in str(w.message) for w in caught)
    written = json.loads((tmp_path / "out" / "import.json").read_text())
    assert written["still_looking"] == list(summary.still_looking) and written["metric_scale"] is False
    with_speed = import_recording(tmp_path / "measured", recording["root"] / "calibration.yaml",
                                  video=recording["root"] / "drive.mp4", speed=recording["root"] / "speed.csv",
                                  progress=False)
    assert with_speed.still_looking == () and with_speed.standing == STILL - 1


def test_still_looking_pairs_follow_the_recordings_noise():
    """A camera's noise adds a floor to every pair's difference: the still pairs are found above any floor,
    and a recording where the car never stops has none, its slowest pairs included."""
    names = ["a", "b", "c", "d", "e"]
    moving = [0.1, 6.0, 7.0, 0.2, 6.5]
    for floor in (0.0, 0.5, 2.0, 4.0):
        assert still_looking_pairs(names, [d + floor for d in moving]) == ["a", "d"], floor
    assert still_looking_pairs(names, [4.6, 6.5, 7.9, 5.0, 7.1]) == []
    assert still_looking_pairs(names, [3.0] * 5) == []  # no pair stands out
    assert still_looking_pairs([], []) == []
