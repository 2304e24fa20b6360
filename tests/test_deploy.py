"""syndist.recording, syndist.deploy, syndist.onnx_export and syndist.predict: a synthetic recording imported and
read back, point clouds against the world's geometry, ONNX, predictions."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from syndist import cli
from syndist.camera_opencv import write_opencv_fisheye
from syndist.data import WoodScapeDataset
from syndist.recording import (
    RecordingError,
    import_recording,
    read_gps_track,
    read_speed_log,
    still_looking_pairs,
)
from syndist.woodscape import woodscape_camera
from syndist.world.renderer import World, render
from syndist.world.rig import FRAME_INTERVAL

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
    with pytest.raises(RecordingError, match=rf"^{re.escape(str(bad))}: unreadable video \(OpenCV's VideoCapture "
                                             r"could not decode a frame\)$"):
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
    (["0.0,10", "0.1,10", "0.1,10"], r"speed.csv:4: time_s 0.1 is not after the previous row's 0.1 \(timestamps"),
    (["0.0,10", "0.2,10", "0.1,10"], r"speed.csv:4: time_s 0.1 is not after the previous row's 0.2 \(timestamps"),
    (["0.0,10", "0.1,10", "0.3,-5"], r"speed.csv:4: expected a finite time and a speed ≥ 0, got 0.3, -5.0$"),
    (["0.0,10", "nan,10"], r"speed.csv:3: expected a finite time and a speed ≥ 0, got nan, 10.0$"),
    (["0.0,10", "0.1,10", "2.0,10"], r"speed.csv:4: a gap of 1.900 s since the previous row \(at most 0.5 s\)$"),
    (["0.0,10", "0.1,fast"], r"speed.csv:3: expected numbers in time_s and speed_kmh, got '0.1', 'fast'$"),
    (["0.0,10"], r"speed.csv: expected at least two rows of readings, got 1$"),
])
def test_bad_speed_files_name_file_and_line(tmp_path, rows, message):
    path = tmp_path / "speed.csv"
    path.write_text("time_s,speed_kmh\n" + "\n".join(rows) + "\n", encoding="utf-8")
    with pytest.raises(RecordingError, match=f"^{re.escape(str(tmp_path))}/{message}"):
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
    from syndist.woodscape import LANEMARKS, ROAD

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
    from syndist.models.pac import pixel_adaptive_conv2d_reference
    from syndist.onnx_export import pixel_adaptive_conv2d_shifted

    generator = torch.Generator().manual_seed(0)
    x, guide = torch.randn(2, 5, 9, 11, generator=generator), torch.randn(2, 4, 9, 11, generator=generator)
    for k in (1, 3, 5):
        weight, bias = torch.randn(6, 5, k, k, generator=generator), torch.randn(6, generator=generator)
        for b in (bias, None):
            torch.testing.assert_close(pixel_adaptive_conv2d_shifted(x, guide, weight, b, 0.7),
                                       pixel_adaptive_conv2d_reference(x, guide, weight, b, 0.7),
                                       atol=1e-5, rtol=1e-5)


def test_exportable_layers_give_the_same_values_and_are_undone():
    from syndist.models.attention import LocalSelfAttention
    from syndist.models.syndistnet import SynDistNet
    from syndist.onnx_export import exportable_layers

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


@pytest.mark.slow  # about a minute: the full network exported, then run by onnxruntime
def test_onnx_export_runs_in_onnxruntime_to_the_same_outputs(tmp_path):
    pytest.importorskip("onnxscript", reason="the ONNX exporter needs onnxscript (pip install 'syndist[onnx]')")
    ort = pytest.importorskip("onnxruntime", reason="needs onnxruntime (pip install 'syndist[onnx]')")
    from syndist.models.syndistnet import SynDistNet
    from syndist.onnx_export import export_onnx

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
    from syndist.models.syndistnet import SynDistNet
    from syndist.onnx_export import export_onnx

    with pytest.raises(ValueError, match="width: expected a multiple of 32"):
        export_onnx(SynDistNet(), tmp_path / "m.onnx", width=100, height=64)


@pytest.mark.parametrize("command", ["import", "export-onnx"])
def test_new_commands_have_help(command, capsys):
    with pytest.raises(SystemExit) as exited:
        cli.main([command, "--help"])
    assert exited.value.code == 0, capsys.readouterr().err
    assert capsys.readouterr().out.startswith(f"usage: syndist {command}")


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


# -- what import, predict and the readers refuse, each by its message ---------------------------------------------
def _frames_folder(recording, folder, count=3):
    folder.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(recording["frames"][:count]):
        cv2.imwrite(str(folder / f"frame_{i:04d}.png"), frame)
    return folder


def test_import_needs_exactly_one_source_and_at_most_one_speed(recording, tmp_path):
    root = recording["root"]
    calibration, video = root / "calibration.yaml", root / "drive.mp4"
    one_source = "^video, frames: expected exactly one of a video file and a folder of frames$"
    with pytest.raises(ValueError, match=one_source):
        import_recording(tmp_path / "out", calibration, progress=False)
    with pytest.raises(ValueError, match=one_source):
        import_recording(tmp_path / "out", calibration, video=video, frames=tmp_path, progress=False)
    with pytest.raises(ValueError, match="^speed, gps: expected at most one of a speed log and a GPS track, got both$"):
        import_recording(tmp_path / "out", calibration, video=video, speed=root / "speed.csv",
                         gps=root / "speed.csv", progress=False)
    with pytest.raises(ValueError, match="^camera_name: expected one of FV, MVL, MVR, RV, got 'XV'$"):
        import_recording(tmp_path / "out", calibration, video=video, camera_name="XV", progress=False)
    with pytest.raises(ValueError, match="^fps: expected the frame rate of the folder of frames, got None$"):
        import_recording(tmp_path / "out", calibration, frames=_frames_folder(recording, tmp_path / "f"),
                         progress=False)
    assert not (tmp_path / "out").exists()


def test_missing_inputs_are_named(recording, tmp_path):
    calibration = recording["root"] / "calibration.yaml"
    with pytest.raises(RecordingError, match=f"^{re.escape(str(tmp_path / 'none.mp4'))}: no such video file$"):
        import_recording(tmp_path / "out", calibration, video=tmp_path / "none.mp4", progress=False)
    with pytest.raises(RecordingError, match=f"^{re.escape(str(tmp_path / 'none'))}: no such folder of frames$"):
        import_recording(tmp_path / "out", calibration, frames=tmp_path / "none", fps=30.0, progress=False)
    with pytest.raises(RecordingError, match=f"^{re.escape(str(tmp_path / 'none.csv'))}: no such speed file$"):
        read_speed_log(tmp_path / "none.csv")
    with pytest.raises(RecordingError, match=f"^{re.escape(str(tmp_path / 'none.gpx'))}: no such GPS file$"):
        read_gps_track(tmp_path / "none.gpx")


def test_a_folder_without_images_and_a_corrupt_frame_are_named(recording, tmp_path):
    calibration = recording["root"] / "calibration.yaml"
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("not a frame", encoding="utf-8")
    with pytest.raises(RecordingError, match=rf"^{re.escape(str(empty))}: no image files \(\.png, \.jpg, \.jpeg, "
                                             r"\.bmp, \.tif, \.tiff\)$"):
        import_recording(tmp_path / "out", calibration, frames=empty, fps=30.0, progress=False)
    folder = _frames_folder(recording, tmp_path / "frames")
    corrupt = folder / "frame_0001.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n" + b"not the rest of a PNG")
    with pytest.raises(RecordingError, match=f"^{re.escape(str(corrupt))}: unreadable image$"):
        with pytest.warns(UserWarning, match="no speed log"):
            import_recording(tmp_path / "out", calibration, frames=folder, fps=30.0, progress=False)


def test_a_video_that_states_no_frame_rate_needs_fps(recording, tmp_path, monkeypatch):
    """A container without a frame rate (OpenCV reports 0): the import asks for ``fps`` instead of guessing."""
    import syndist.recording as recording_module

    opened = recording_module.cv2.VideoCapture

    class WithoutRate:  # the recording's video as OpenCV opens a file whose header has no rate
        def __init__(self, path):
            self.capture = opened(path)

        def get(self, prop):
            return 0.0 if prop == cv2.CAP_PROP_FPS else self.capture.get(prop)

        def __getattr__(self, name):
            return getattr(self.capture, name)

    monkeypatch.setattr(recording_module.cv2, "VideoCapture", WithoutRate)
    video = recording["root"] / "drive.mp4"
    with pytest.raises(RecordingError, match=f"^{re.escape(str(video))}: the video states no frame rate; pass fps$"):
        import_recording(tmp_path / "out", recording["root"] / "calibration.yaml", video=video, progress=False)


def test_a_recording_that_gives_no_sample_is_named(recording, tmp_path):
    root = recording["root"]
    with pytest.raises(RecordingError, match=rf"^{re.escape(str(root / 'drive.mp4'))}: no sample written "
                                             rf"\({FRAMES} frames, 0 standing pairs skipped, every=10\)$"):
        import_recording(tmp_path / "out", root / "calibration.yaml", video=root / "drive.mp4",
                         speed=root / "speed.csv", every=10, progress=False)
    # a recording where the car stands throughout: every pair is skipped
    standing = tmp_path / "standing.csv"
    standing.write_text("time_s,speed_kmh\n0.0,0\n0.25,0\n", encoding="utf-8")
    with pytest.raises(RecordingError, match=rf"\({FRAMES} frames, {FRAMES - 1} standing pairs skipped, every=1\)$"):
        import_recording(tmp_path / "out", root / "calibration.yaml", video=root / "drive.mp4", speed=standing,
                         progress=False)


def test_an_image_that_cannot_be_written_is_named(recording, tmp_path):
    root = recording["root"]
    blocked = tmp_path / "out" / "rgb_images" / "00000_FV.png"
    blocked.mkdir(parents=True)  # a folder where the first sample's image goes
    with pytest.raises(OSError, match=f"^{re.escape(str(blocked))}: could not write the image$"):
        import_recording(tmp_path / "out", root / "calibration.yaml", video=root / "drive.mp4",
                         speed=root / "speed.csv", progress=False)


def test_bad_speed_header_and_gps_tracks_are_named(tmp_path):
    header = tmp_path / "header.csv"
    header.write_text("time,speed\n0.0,10\n", encoding="utf-8")
    with pytest.raises(RecordingError, match=rf"^{re.escape(str(header))}:1: expected a header with time_s and "
                                             r"speed_kmh \(or speed_mps\), got time,speed$"):
        read_speed_log(header)
    gap = tmp_path / "gap.csv"
    gap.write_text("time_s,latitude,longitude\n0.0,48.0,11.0\n0.5,48.0001,11.0\n3.5,48.0002,11.0\n", encoding="utf-8")
    with pytest.raises(RecordingError, match=rf"^{re.escape(str(gap))}:4: a gap of 3.000 s since the previous fix "
                                             r"\(at most 2.0 s\)$"):
        read_gps_track(gap)
    broken = tmp_path / "broken.gpx"
    broken.write_text('<?xml version="1.0"?>\n<gpx>\n<trk><trkseg>\n<trkpt lat="48" lon="11">\n</gpx>\n',
                      encoding="utf-8")
    with pytest.raises(RecordingError, match=rf"^{re.escape(str(broken))}:5: not a GPX \(XML\) file: mismatched tag"):
        read_gps_track(broken)
    timeless = tmp_path / "timeless.gpx"
    timeless.write_text('<gpx><trk><trkseg><trkpt lat="48" lon="11"><time>2024-05-01T10:00:00Z</time></trkpt>'
                        '<trkpt lat="48.0001" lon="11"></trkpt></trkseg></trk></gpx>', encoding="utf-8")
    with pytest.raises(RecordingError, match=rf"^{re.escape(str(timeless))}: track point 2: expected lat, lon "
                                             r"attributes and an ISO 8601 <time>, got '48.0001', '11', None$"):
        read_gps_track(timeless)


def test_weights_files_that_are_not_a_networks_are_named(tmp_path):
    from syndist.models.syndistnet import SynDistNet, SynDistNetConfig
    from syndist.onnx_export import load_network, load_state_dict_file

    with pytest.raises(FileNotFoundError, match=f"^{re.escape(str(tmp_path / 'none.pt'))}: no such weights file$"):
        load_state_dict_file(tmp_path / "none.pt")
    with pytest.raises(FileNotFoundError, match=f"^{re.escape(str(tmp_path / 'none.pt'))}: no such checkpoint or "
                                                "weights file$"):
        load_network(tmp_path / "none.pt")
    text = tmp_path / "notes.pt"
    text.write_text("weights, I promise", encoding="utf-8")
    with pytest.raises(ValueError, match=rf"^{re.escape(str(text))}: not a file written by torch.save "
                                         r"\(UnpicklingError\)$"):
        load_network(text)
    # the weights of a network without attention, read as the default network (with attention)
    small = SynDistNetConfig(use_attention=False, use_semantic_head=False, use_semantic_guidance=False)
    torch.manual_seed(0)
    weights = tmp_path / "small.pt"
    torch.save(SynDistNet(small).state_dict(), weights)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(weights))}: not a state dict of "
                                         r"SynDistNet\(SynDistNetConfig\(encoder_depth=18, use_attention=True, .*\)\): "
                                         r"missing keys: encoder\.layer3\.0\.conv2\.rel_rows, .* and \d+ more; "
                                         r"unexpected keys: encoder\.layer3\.0\.conv2\.weight, .* and 1 more$"):
        load_network(weights)  # a state dict: the default SynDistNetConfig builds the network
    assert load_network(weights, small)[0].config == small  # its own configuration loads it


def test_predict_recording_refuses_bad_arguments_and_an_unwritable_video(recording, tmp_path):
    from syndist.deploy import point_cloud
    from syndist.predict import predict_recording
    from tests.train_helpers import tiny_checkpoint

    with pytest.raises(ValueError, match="^images, video: expected exactly one of a list of images and a video file$"):
        predict_recording(tmp_path / "none.pt", tmp_path / "out")
    expected_frame = "^frame: expected one of camera, vehicle, got 'world'$"
    with pytest.raises(ValueError, match=expected_frame):
        predict_recording(tmp_path / "none.pt", tmp_path / "out", video=recording["root"] / "drive.mp4",
                          frame="world")
    with pytest.raises(ValueError, match=expected_frame):
        point_cloud(recording["renders"][0].range_map, recording["camera"], frame="world")
    checkpoint = tiny_checkpoint(tmp_path / "tiny.pt")
    image = tmp_path / "folder" / "rgb_images" / "00000_FV.png"  # a WoodScape layout without calibration_data
    image.parent.mkdir(parents=True)
    cv2.imwrite(str(image), recording["frames"][0])
    expected = image.parents[1] / "calibration_data" / "calibration" / "00000_FV.json"
    with pytest.raises(RecordingError, match=rf"^{re.escape(str(image))}: no calibration for the point cloud: "
                                             rf"{re.escape(str(expected))} does not exist \(pass calibration\)$"):
        predict_recording(checkpoint, tmp_path / "out", images=[image], point_clouds=True, progress=False)
    target = tmp_path / "taken"
    target.mkdir()  # a folder where the video of the predictions would go
    with pytest.raises(OSError, match=f"^{re.escape(str(target))}: OpenCV's VideoWriter could not open it \\(mp4v\\)$"):
        predict_recording(checkpoint, tmp_path / "out", video=recording["root"] / "drive.mp4", video_out=target,
                          progress=False)


def test_export_onnx_without_onnx_says_what_to_install(tmp_path, monkeypatch):
    from syndist.models.syndistnet import SynDistNet
    from syndist.onnx_export import export_onnx

    monkeypatch.setitem(sys.modules, "onnx", None)  # as if it were not installed: `import onnx` fails
    with pytest.raises(ImportError, match=r"^export_onnx needs the onnx package: pip install 'syndist\[onnx\]'$"):
        export_onnx(SynDistNet(), tmp_path / "m.onnx", width=64, height=64)
