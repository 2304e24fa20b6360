"""Your own camera, end to end: a synthetic recording (an mp4, an OpenCV calibration converted from the
synthetic camera, a speed log) → ``syndist import`` → ``syndist train`` (2 steps) → ``syndist predict`` (a
PLY per frame, a video of the predictions) and ``syndist export-onnx`` of the trained checkpoint, through the
command line's entry point. The point clouds are checked against the camera's own rays and the synthetic
world's geometry."""

from __future__ import annotations

import shlex
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from syndist import cli
from syndist.camera import FisheyeCamera
from syndist.camera_opencv import write_opencv_fisheye
from syndist.woodscape import LANEMARKS, ROAD, woodscape_camera
from syndist.world.raycast import trace
from syndist.world.renderer import World, render
from syndist.world.rig import FRAME_INTERVAL
from tests.train_helpers import TINY

pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.train]  # every test reads a run that trained

SIZE = (128, 96)  # the recording
NETWORK = (64, 32)  # the network (TINY's data.width, data.height)
FRAMES = 6
START = 0.4  # s: the world's time of the first frame
ROOT = Path(__file__).resolve().parents[1]
PLY_DTYPE = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]


def read_ply(path) -> np.ndarray:
    header, body = path.read_bytes().split(b"end_header\n", 1)
    assert f"element vertex {len(body) // 15}" in header.decode("ascii").splitlines()
    return np.frombuffer(body, dtype=PLY_DTYPE)


def ply_points(path) -> torch.Tensor:
    vertices = read_ply(path)
    return torch.from_numpy(np.stack([vertices["x"], vertices["y"], vertices["z"]]).astype(np.float32))


def chapter_train_command(data: Path, out: Path, *extra: str) -> list[str]:
    """Chapter 11's ``syndist train`` command for a recording, read from the chapter (its bash block), with
    the folders replaced and ``TINY``'s sizes (and ``extra``) added to its overrides."""
    text = (ROOT / "book" / "11_your_own_camera.py").read_text(encoding="utf-8")
    block = text.split("# syndist train --config configs/laptop.yaml", 1)[1].split("# CKPT=", 1)[0]
    line = "train --config configs/laptop.yaml" + block.replace("\\\n#", " ")
    words = shlex.split(line.replace("data/mine", str(data)).replace("runs/mine", str(out)))
    words[words.index("configs/laptop.yaml")] = str(ROOT / "configs" / "laptop.yaml")
    at = words.index("--set") + 1
    return [*words[:at], *TINY, *extra, *words[at:]]


@pytest.fixture(scope="module")
def run(module_tmp):
    """The whole round trip once; each test checks one of its products."""
    root = module_tmp / "own_camera"
    root.mkdir()
    camera = woodscape_camera("FV", *SIZE)
    K, D, report = camera.to_opencv_fisheye()
    assert report.ok
    write_opencv_fisheye(root / "calibration.yaml", K, D, *SIZE, extrinsic=camera.extrinsic[0].numpy())
    world = World.generate(seed=4, duration=1.5, speed_kmh=25.0)
    times = [START + i * FRAME_INTERVAL for i in range(FRAMES)]
    writer = cv2.VideoWriter(str(root / "drive.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, SIZE)
    assert writer.isOpened(), "OpenCV has no mp4v encoder"
    renders = [render(world, camera, t, supersample=1) for t in times]
    for r in renders:
        rgb = (r.image[0].permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
        writer.write(np.ascontiguousarray(rgb[..., ::-1]))
    writer.release()
    (root / "speed.csv").write_text("time_s,speed_kmh\n" + "".join(f"{i / 30:.6f},25.0\n" for i in range(FRAMES)),
                                    encoding="utf-8")
    imported = root / "imported"
    assert cli.main(["import", "--video", str(root / "drive.mp4"), "--calibration", str(root / "calibration.yaml"),
                     "--speed", str(root / "speed.csv"), "--out", str(imported)]) == 0
    assert cli.main(chapter_train_command(imported, root / "run", "schedule.max_steps=2")) == 0
    checkpoint = root / "run" / "checkpoints" / "step_0000002.pt"
    assert checkpoint.is_file()
    assert cli.main(["predict", "--checkpoint", str(checkpoint), "--input", str(imported / "rgb_images"),
                     "--out", str(root / "images"), "--point-clouds", "--frame", "vehicle"]) == 0
    assert cli.main(["predict", "--checkpoint", str(checkpoint), "--input", str(root / "drive.mp4"),
                     "--calibration", str(root / "calibration.yaml"), "--point-clouds",
                     "--out", str(root / "video")]) == 0
    return {"root": root, "camera": camera, "world": world, "times": times, "renders": renders,
            "imported": imported, "checkpoint": checkpoint}


def test_import_train_predict_writes_a_point_cloud_per_frame(run):
    samples = sorted(p.stem for p in (run["imported"] / "rgb_images").glob("*.png"))
    assert len(samples) == FRAMES - 1  # every frame but the first has a previous one
    assert sorted(p.stem for p in (run["root"] / "images").glob("*.ply")) == samples
    assert {p.name for p in (run["root"] / "images").glob(f"{samples[0]}_*.png")} == {
        f"{samples[0]}_distance.png", f"{samples[0]}_distance_raw.png"}  # a distance-only network
    assert sorted(p.name for p in (run["root"] / "video").glob("*.ply")) == [
        f"drive_{i:05d}.ply" for i in range(FRAMES)]


def _prediction(checkpoint, rgb: np.ndarray) -> torch.Tensor:
    """The trained network's distance for an RGB uint8 image, resized as the readers do (OpenCV, area)."""
    from syndist.checkpoint import load_model

    model, _ = load_model(checkpoint)
    small = cv2.resize(rgb, NETWORK, interpolation=cv2.INTER_AREA)
    with torch.no_grad():
        return model(torch.from_numpy(np.ascontiguousarray(small)).permute(2, 0, 1)[None].float() / 255)["distance"]


def test_predicted_point_cloud_is_rays_times_distance(run):
    """The PLY of an imported image, vehicle frame: one point per pixel inside the lens, R·(ray × predicted
    distance) + t, with the rays of the calibration the import wrote, resized to the network's size."""
    from syndist.data import read_png

    name = "00002_FV"
    rgb = read_png(run["imported"] / "rgb_images" / f"{name}.png", cv2.IMREAD_COLOR)
    distance = _prediction(run["checkpoint"], rgb)  # 1×1×32×64
    camera = FisheyeCamera.from_woodscape(run["imported"] / "calibration_data" / "calibration" / f"{name}.json")
    camera = camera.resize(*NETWORK)
    rays = camera.rays().reshape(3, -1)
    inside = camera.fov_mask().reshape(-1)
    R, t = camera.extrinsic[0, :3, :3], camera.extrinsic[0, :3, 3:]
    expected = (R @ (rays * distance.reshape(1, -1)) + t)[:, inside]
    points = ply_points(run["root"] / "images" / f"{name}.ply")
    assert points.shape == expected.shape and points.shape[1] > 0.5 * NETWORK[0] * NETWORK[1]
    torch.testing.assert_close(points, expected, atol=1e-4, rtol=1e-5)
    # colours: the network's input at the same pixels
    small = cv2.resize(rgb, NETWORK, interpolation=cv2.INTER_AREA).reshape(-1, 3)[inside.numpy()]
    vertices = read_ply(run["root"] / "images" / f"{name}.ply")
    assert np.abs(vertices["red"].astype(int) - small[:, 0]).max() <= 1


def test_video_point_cloud_in_the_camera_frame(run):
    """A frame of the video (decoded by OpenCV here too), camera frame: the points are ray × distance, so
    their norms are the predicted distances (unit rays) and their directions the camera's rays."""
    capture = cv2.VideoCapture(str(run["root"] / "drive.mp4"))
    for _ in range(3):
        ok, bgr = capture.read()
    capture.release()
    assert ok
    distance = _prediction(run["checkpoint"], np.ascontiguousarray(bgr[..., ::-1]))
    camera = FisheyeCamera.from_opencv_file(run["root"] / "calibration.yaml").resize(*NETWORK)
    inside = camera.fov_mask().reshape(-1)
    points = ply_points(run["root"] / "video" / "drive_00002.ply")
    torch.testing.assert_close(points.norm(dim=0), distance.reshape(-1)[inside], atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(points / points.norm(dim=0), camera.rays().reshape(3, -1)[:, inside],
                               atol=1e-5, rtol=0)


def test_prediction_video_has_every_frame(run):
    capture = cv2.VideoCapture(str(run["root"] / "video" / "drive_predictions.mp4"))
    frames = []
    while (grabbed := capture.read())[0]:
        frames.append(grabbed[1])
    size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    capture.release()
    assert len(frames) == FRAMES
    assert size == (2 * NETWORK[0], NETWORK[1])  # the input | the distance (no semantic head)
    # the left half is the network's input: the recording, resized (two lossy mp4 encodings apart)
    capture = cv2.VideoCapture(str(run["root"] / "drive.mp4"))
    first = cv2.resize(capture.read()[1], NETWORK, interpolation=cv2.INTER_AREA)
    capture.release()
    assert np.abs(frames[0][:, : NETWORK[0]].astype(float) - first).mean() < 8  # of 255


def test_ground_truth_point_cloud_matches_the_world(run):
    """The point cloud of a frame's ground-truth distance, through the calibration that went OpenCV file →
    import → WoodScape JSON, against the world's own geometry: the points where the same rays, cast into the
    world by its ray tracer, hit it. The lens went through a polynomial fit (under 0.5 px), so a pixel's
    ray differs a little from the renderer's: on the road (a smooth surface) the points agree to 0.5 % of the
    distance at 99 % of the pixels, and the road points lie on the ground plane z = 0 to 1 cm."""
    from syndist.deploy import point_cloud

    frame = 3
    render_, t = run["renders"][frame], run["times"][frame]
    name = f"{frame - 1:05d}_FV"  # sample n holds frame n + 1
    camera = FisheyeCamera.from_woodscape(run["imported"] / "calibration_data" / "calibration" / f"{name}.json")
    points, _, valid = point_cloud(render_.range_map, camera, frame="vehicle")
    world_from_vehicle = run["world"].world_from_vehicle(t).float()
    in_world = world_from_vehicle[:3, :3] @ points[0] + world_from_vehicle[:3, 3:]
    # the world's own points: the imported camera's rays, cast by the ray tracer from the camera's position
    pose = run["world"].world_from_camera(camera, t).float()
    directions = torch.einsum("ij,jhw->ihw", pose[0, :3, :3], camera.rays()[0])[None]
    hit, _ = trace(run["world"].primitives_at(t), pose[:, :3, 3], directions)
    world_points = pose[0, :3, 3:] + directions[0].reshape(3, -1) * hit.reshape(1, -1)
    road = valid[0] & ((render_.semantic[0] == ROAD) | (render_.semantic[0] == LANEMARKS)).reshape(-1)
    assert int(road.sum()) > 2000
    error = (in_world - world_points).norm(dim=0)[road] / render_.range_map.reshape(-1)[road]
    assert float(torch.quantile(error, 0.99)) < 0.005  # measured: 0.28 %, the median 0.003 %
    assert float(in_world[2, road].abs().max()) < 0.01  # metres; measured: 6 mm


def test_export_onnx_takes_a_training_checkpoint(run, tmp_path):
    """`syndist export-onnx --checkpoint RUN/checkpoints/step_*.pt`: the network built from the run's own
    configuration (distance only, 64×32 by default), run by onnxruntime to the checkpoint's outputs."""
    pytest.importorskip("onnxscript", reason="the ONNX exporter needs onnxscript (pip install 'syndist[onnx]')")
    ort = pytest.importorskip("onnxruntime", reason="needs onnxruntime (pip install 'syndist[onnx]')")
    from syndist.checkpoint import load_model

    path = tmp_path / "model.onnx"
    assert cli.main(["export-onnx", "--checkpoint", str(run["checkpoint"]), "--out", str(path)]) == 0
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [o.name for o in session.get_outputs()] == ["distance"]
    assert session.get_inputs()[0].shape == [1, 3, NETWORK[1], NETWORK[0]]
    image = torch.rand(1, 3, NETWORK[1], NETWORK[0], generator=torch.Generator().manual_seed(0))
    model, _ = load_model(run["checkpoint"])
    with torch.no_grad():
        expected = model(image)["distance"]
    (distance,) = session.run(None, {"image": image.numpy()})
    np.testing.assert_allclose(distance, expected.numpy(), atol=1e-4, rtol=1e-5)


def test_predict_errors_name_the_file(run, tmp_path, capsys):
    # a video with point clouds but no calibration
    assert cli.main(["predict", "--checkpoint", str(run["checkpoint"]), "--input", str(run["root"] / "drive.mp4"),
                     "--point-clouds", "--out", str(tmp_path)]) == 1
    assert capsys.readouterr().err.endswith(f"syndist predict: {run['root'] / 'drive.mp4'}: no calibration for the "
                                            "point cloud (pass calibration: an OpenCV FileStorage file or a WoodScape "
                                            "JSON)\n")  # after the progress bar
    # the vehicle frame needs an extrinsic
    K, D, _ = run["camera"].to_opencv_fisheye()
    bare = write_opencv_fisheye(tmp_path / "bare.yaml", K, D, *SIZE)
    assert cli.main(["predict", "--checkpoint", str(run["checkpoint"]), "--input", str(run["root"] / "drive.mp4"),
                     "--point-clouds", "--calibration", str(bare), "--frame", "vehicle", "--out", str(tmp_path)]) == 1
    assert "needs the camera → vehicle extrinsic" in capsys.readouterr().err
    # a calibration of another size
    small = write_opencv_fisheye(tmp_path / "small.yaml", K, D, 64, 48)
    assert cli.main(["predict", "--checkpoint", str(run["checkpoint"]), "--input", str(run["root"] / "drive.mp4"),
                     "--point-clouds", "--calibration", str(small), "--out", str(tmp_path)]) == 1
    assert "the calibration is for 64×48" in capsys.readouterr().err


def test_chapter_command_trains_on_a_calibration_without_extrinsic(run, tmp_path, capsys):
    """A ``cv2.fisheye.calibrate`` file has no extrinsic: the chapter's command (``pose_prior=free``) trains
    on it, and the laptop configuration's planar prior alone is refused, naming the remedy. With the
    extrinsic (the round trip's calibration) the planar prior trains."""
    camera = run["camera"]
    K, D, _ = camera.to_opencv_fisheye()
    write_opencv_fisheye(tmp_path / "calibration.yaml", K, D, *SIZE)
    imported = tmp_path / "imported"
    assert cli.main(["import", "--video", str(run["root"] / "drive.mp4"), "--calibration",
                     str(tmp_path / "calibration.yaml"), "--speed", str(run["root"] / "speed.csv"),
                     "--out", str(imported)]) == 0
    command = chapter_train_command(imported, tmp_path / "free", "schedule.max_steps=1")
    assert cli.main(command) == 0
    assert (tmp_path / "free" / "checkpoints" / "step_0000001.pt").is_file()
    capsys.readouterr()
    planar = [word for word in chapter_train_command(imported, tmp_path / "planar", "schedule.max_steps=1")
              if word != "pose_prior=free"]
    assert cli.main(planar) == 1
    error = capsys.readouterr().err
    assert "extrinsic is the identity" in error and "set pose_prior=free" in error
    with_extrinsic = [word for word in chapter_train_command(run["imported"], tmp_path / "mounted",
                                                             "schedule.max_steps=1") if word != "pose_prior=free"]
    assert cli.main(with_extrinsic) == 0
