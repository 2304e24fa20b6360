# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # I · Your own data: file formats and export plumbing
#
# Chapter 11 takes the course to a camera of the reader's own: an OpenCV fisheye calibration fitted by
# WoodScape's polynomial, a recording imported into WoodScape's layout, point clouds and an ONNX export.
# Around each of those ideas sits code that a reader needs to trust but not to read first; it is here:
#
# 1. the **calibration files**: `cv2.FileStorage`'s YAML, XML and JSON, read and written, every error naming
#    the file and the key;
# 2. the **recording import's validation**: the speed log (a CSV checked line by line and interpolated at
#    the frames' times) or a GPS track, and the frame readers (a video, a folder of images);
# 3. the **ONNX export's plumbing**: the attention and pixel-adaptive layers swapped for forms made of
#    standard operators, the export itself, and loading a checkpoint for `syndist export-onnx`;
# 4. **predictions out**: what `syndist predict` writes for a camera of one's own, a point cloud per frame
#    and a video of a video's predictions.
#
# They export into `syndist.camera_opencv` (1), `syndist.recording` (2), `syndist.onnx_export` (3) and
# `syndist.predict` (4); the tests of `tests/test_deploy.py`,
# `tests/test_gps_track.py`, `tests/test_own_camera_roundtrip.py` and `tests/test_opencv_calibration.py`
# exercise each error path.

# %%
#| hide
import csv  # noqa: F401 (the exported cells below use these in the package)
import dataclasses
import json  # noqa: F401
import math  # noqa: F401
import tempfile
import warnings  # noqa: F401
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import matplotlib.pyplot as plt
import numpy as np
import torch

from syndist.camera import FisheyeCamera
from syndist.camera_opencv import LensFitError, _opencv_matrices, fisheye_from_opencv
from syndist.deploy import FRAMES, point_cloud, write_ply
from syndist.grading import check, compare
from syndist.predict import _input_crop, network_input, prediction_images  # appendix F
from syndist.recording import FRAME_SUFFIXES, RecordingError
from syndist.validation import check_size
from syndist.writers import write_png  # appendix B's writer

torch.manual_seed(0)
scratch = tempfile.TemporaryDirectory(prefix="syndist_appendix_i_")  # removed when the kernel stops
folder = Path(scratch.name)

# %% [markdown]
# ## 1 · Calibration files
#
# `cv2.fisheye.calibrate` gives `K` and `D`; they are usually saved with `cv2.FileStorage` as YAML, XML or
# JSON. `read_opencv_fisheye` reads those (and ROS's `camera_matrix` / `distortion_coefficients` names),
# `write_opencv_fisheye` writes them, and `FisheyeCamera.from_opencv_file` does both steps; every error
# names the file and the key.

# %%
#| export camera_opencv
import cv2

_OPENCV_KEYS = {"K": ("K", "camera_matrix", "cameraMatrix"), "D": ("D", "distortion_coefficients", "dist_coeffs"),
                "width": ("image_width", "width"), "height": ("image_height", "height")}


def _file_node(storage, names: tuple[str, ...]):
    for name in names:
        node = storage.getNode(name)
        if not node.empty():
            return name, node
    return None, None


def _node_numbers(node, path: Path, key: str) -> np.ndarray:
    """A FileStorage node as float64 numbers: a matrix (``!!opencv-matrix``), a sequence, a ``data`` map
    (ROS's camera_info), or one number."""
    if node.isMap() and not node.getNode("data").empty():
        node = node.getNode("data")
    if node.isSeq():
        values = [node.at(i) for i in range(node.size())]
        if not all(v.isReal() or v.isInt() for v in values):
            raise ValueError(f"{path}: {key}: expected numbers, got a sequence of something else")
        return np.array([v.real() for v in values], dtype=np.float64)
    if node.isReal() or node.isInt():
        return np.array([node.real()], dtype=np.float64)
    try:
        matrix = node.mat()
    except cv2.error:  # OpenCV 5 raises for a node that is no matrix (text, a map); older versions give None
        matrix = None
    if matrix is None:
        raise ValueError(f"{path}: {key}: expected a matrix or a list of numbers")
    return np.asarray(matrix, dtype=np.float64)


def read_opencv_fisheye(path) -> dict:
    """An OpenCV fisheye calibration file (``cv2.FileStorage``: YAML, XML or JSON) as a dict.

    Reads ``K`` (or ``camera_matrix``, 3×3: a matrix or 9 numbers), ``D`` (or ``distortion_coefficients``,
    four numbers), ``image_width`` / ``image_height`` (or ``width`` / ``height``) and, optionally,
    ``extrinsic`` (a 4×4 camera → vehicle transform, ISO 8855 vehicle frame). This is what
    ``cv2.FileStorage.write`` produces after ``cv2.fisheye.calibrate`` (see :func:`write_opencv_fisheye`).

    Returns:
        ``{"K": 3×3, "D": (4,), "width": int, "height": int, "extrinsic": 4×4 or None}`` (numpy float64).

    Raises:
        FileNotFoundError: no such file. ValueError: naming the file and the key: unreadable, a key missing,
            a matrix of the wrong size (for D: a count other than 4, which is cv2's pinhole model), a NaN or
            infinite value, a K with skew or a non-positive focal length.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such calibration file")
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        opened = storage.isOpened()
    except (cv2.error, SystemError) as error:  # OpenCV 5's binding raises SystemError from the cv2.error
        reason = error if isinstance(error, cv2.error) else error.__context__
        if not isinstance(reason, cv2.error):
            raise
        raise ValueError(f"{path}: not an OpenCV FileStorage file (YAML, XML or JSON): {reason.msg.strip()}") \
            from None
    if not opened:
        raise ValueError(f"{path}: not an OpenCV FileStorage file (YAML, XML or JSON)")
    try:
        found = {}
        for field, names in _OPENCV_KEYS.items():
            key, node = _file_node(storage, names)
            if node is None:
                raise ValueError(f"{path}: missing key '{names[0]}' (or {', '.join(repr(n) for n in names[1:])})")
            found[field] = (key, _node_numbers(node, path, key))
        key, K = found["K"]
        if K.size != 9:
            raise ValueError(f"{path}: {key}: expected a 3×3 camera matrix (9 numbers), got {K.size} numbers")
        key, D = found["D"]
        if D.size != 4:
            raise ValueError(f"{path}: {key}: expected the 4 coefficients k1..k4 of cv2.fisheye, got {D.size}"
                             + (" (that is cv2's pinhole distortion model)" if D.size >= 5 else ""))
        _opencv_matrices(K.reshape(3, 3), D, (f"{path}: {found['K'][0]}", f"{path}: {key}"))  # finite, no skew
        size = {}
        for field in ("width", "height"):
            key, value = found[field]
            if value.size != 1 or value[0] != round(value[0]) or value[0] < 1:
                raise ValueError(f"{path}: {key}: expected a positive whole number of pixels, got {value.tolist()}")
            size[field] = int(value[0])
        extrinsic = None
        node = storage.getNode("extrinsic")
        if not node.empty():
            extrinsic = _node_numbers(node, path, "extrinsic")
            if extrinsic.size != 16:
                raise ValueError(f"{path}: extrinsic: expected a 4×4 matrix, got {extrinsic.size} numbers")
            extrinsic = extrinsic.reshape(4, 4)
    finally:
        storage.release()
    return {"K": K.reshape(3, 3), "D": D.reshape(4), **size, "extrinsic": extrinsic}


def write_opencv_fisheye(path, K, D, width: int, height: int, extrinsic=None) -> Path:
    """Write an OpenCV fisheye calibration with ``cv2.FileStorage`` (format from the suffix: .yaml/.yml,
    .xml or .json), in the keys :func:`read_opencv_fisheye` reads first."""
    K, D = _opencv_matrices(K, D)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", int(width))
    storage.write("image_height", int(height))
    storage.write("K", K)
    storage.write("D", D.reshape(1, 4))
    if extrinsic is not None:
        storage.write("extrinsic", np.asarray(extrinsic, dtype=np.float64).reshape(4, 4))
    storage.release()
    return path


def fisheye_from_opencv_file(path, max_error: float = 1.0, dtype: torch.dtype = torch.float32,
                             device=None, max_angle: float | None = None) -> FisheyeCamera:
    """``FisheyeCamera.from_opencv_file(path)``: :func:`read_opencv_fisheye`, then
    :meth:`FisheyeCamera.from_opencv_fisheye` over the field of view ``max_angle`` (errors name the file)."""
    calibration = read_opencv_fisheye(path)
    try:
        return fisheye_from_opencv(calibration["K"], calibration["D"], calibration["width"],
                                   calibration["height"], calibration["extrinsic"], max_error, dtype, device,
                                   max_angle=max_angle)
    except LensFitError as error:
        raise LensFitError(f"{path}: {error}", error.report) from None
    except ValueError as error:  # what the file's values are refused for beyond the reader's checks
        raise ValueError(f"{path}: {error}") from None


# %% [markdown]
# The check: a calibration written in each of the three formats reads back exactly, extrinsic included; a
# file in ROS's names reads too; and the two mistakes a reader is most likely to make, a missing key and
# OpenCV's *pinhole* distortion (five coefficients) instead of the fisheye's four, are refused with a
# message that names the file and the key.

# %%
from syndist.camera_opencv import read_opencv_fisheye, write_opencv_fisheye

K_TYPICAL = np.array([[190.978, 0.0, 254.932], [0.0, 190.973, 256.897], [0.0, 0.0, 1.0]])
D_TYPICAL = np.array([0.0034824, 0.00071503, -0.0020532, 0.00020294])
extrinsic = np.eye(4)
extrinsic[:3, 3] = (3.7, 0.0, 0.6)  # a front camera 3.7 m ahead of the rear axle, 0.6 m up
for suffix in (".yaml", ".xml", ".json"):
    written = write_opencv_fisheye(folder / f"calibration{suffix}", K_TYPICAL, D_TYPICAL, 512, 512, extrinsic)
    back = read_opencv_fisheye(written)
    compare(f"{suffix}: K", torch.from_numpy(back["K"]), torch.from_numpy(K_TYPICAL), atol=0, rtol=0)
    compare(f"{suffix}: D", torch.from_numpy(back["D"]), torch.from_numpy(D_TYPICAL), atol=0, rtol=0)
    compare(f"{suffix}: extrinsic", torch.from_numpy(back["extrinsic"]), torch.from_numpy(extrinsic), atol=0, rtol=0)
    check((back["width"], back["height"]) == (512, 512), f"{suffix}: the image size reads back")

ros = cv2.FileStorage(str(folder / "ros.yaml"), cv2.FILE_STORAGE_WRITE)
ros.write("width", 512)
ros.write("height", 512)
ros.write("camera_matrix", K_TYPICAL)
ros.write("distortion_coefficients", D_TYPICAL.reshape(1, 4))
ros.release()
check(np.array_equal(read_opencv_fisheye(folder / "ros.yaml")["K"], K_TYPICAL), "ROS's key names read too")


def refusal(path) -> str:
    """The message with which ``read_opencv_fisheye`` refuses ``path`` ('' if it does not)."""
    try:
        read_opencv_fisheye(path)
    except ValueError as error:
        return str(error)
    return ""


broken = cv2.FileStorage(str(folder / "pinhole.yaml"), cv2.FILE_STORAGE_WRITE)
broken.write("image_width", 512)
broken.write("image_height", 512)
broken.write("K", K_TYPICAL)
broken.write("D", np.zeros((1, 5)))
broken.release()
missing = folder / "missing.yaml"
missing.write_text("%YAML:1.0\n---\nimage_width: 512\nimage_height: 512\nD: [0, 0, 0, 0]\n", encoding="utf-8")
for path, words in [(folder / "pinhole.yaml", "pinhole"), (missing, "missing key 'K'")]:
    message = refusal(path)
    print(message)
    check(str(path) in message and words in message, f"{path.name} is refused, naming the file and '{words}'")

# %% [markdown]
# ## 2 · The recording import's validation
#
# `import_recording` (chapter 11) reads three things a reader brings, and each can be wrong in its own way.
# The **speed log** is a CSV with a header, `time_s` (seconds from the first frame) and `speed_kmh` (or
# `speed_mps`), increasing in time and without gaps longer than `max_gap` seconds; `read_speed_log` checks it
# line by line, and `SpeedLog.at` interpolates it linearly at each frame's time, refusing a frame the log does
# not cover. A car without a speed log may have a **GPS track** instead (a CSV of `time_s`, `latitude`,
# `longitude`, or a GPX file): `read_gps_track` turns each pair of consecutive fixes into the mean speed of
# their interval, the great-circle distance between them by the haversine formula on a sphere of the Earth's
# mean radius $R$ = 6,371,008.8 m,
#
# $$d = 2R\,\operatorname{asin}\sqrt{\sin^2\frac{\Delta\varphi}{2}
#   + \cos\varphi_1\cos\varphi_2\sin^2\frac{\Delta\lambda}{2}}, \qquad v = \frac{d}{\Delta t},$$
#
# placed at the interval's middle and checked fix by fix like the speed log. The **frames** come from
# OpenCV's `VideoCapture`, whose frame rate must be stated, or from a folder of images in name order. They
# are written by the writers of `syndist generate` ([appendix B](b_dataset_formats.py): `write_png`, here
# with the frames in OpenCV's BGR order and a faster compression, and `write_json`), which raise an error
# naming the path rather than returning `False` as `cv2.imwrite` does. Without a speed log,
# `still_looking_pairs` lists the pairs whose images hardly differ, where the car probably stood.

# %%
#| export recording
@dataclass(frozen=True)
class SpeedLog:
    """A speed log: times (s, from the first frame) and speeds (km/h), increasing in time."""

    time: np.ndarray
    speed_kmh: np.ndarray

    def at(self, time: np.ndarray, path: Path) -> np.ndarray:
        """Speeds (km/h) at ``time`` (s) by linear interpolation; times outside the log are an error."""
        time = np.asarray(time, dtype=np.float64)
        outside = (time < self.time[0] - 1e-6) | (time > self.time[-1] + 1e-6)
        if outside.any():
            first = float(time[outside][0])
            raise RecordingError(f"{path}: the log covers {self.time[0]:.3f} s to {self.time[-1]:.3f} s, "
                                 f"but a frame is at {first:.3f} s")
        return np.interp(time, self.time, self.speed_kmh)


def read_speed_log(path, max_gap: float = 0.5) -> SpeedLog:
    """A speed CSV: a header with ``time_s`` and ``speed_kmh`` (or ``speed_mps``), one row per reading.

    Raises:
        RecordingError: naming the file and the line: a missing column, a value that is not a finite number,
            a negative speed, a time not after the previous one, a gap longer than ``max_gap`` seconds, fewer
            than two rows.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such speed file")
    with path.open(newline="", encoding="utf-8") as file:
        reader = csv.DictReader(file)
        columns = [c.strip() for c in (reader.fieldnames or [])]
        reader.fieldnames = columns
        speed_column = next((c for c in ("speed_kmh", "speed_mps") if c in columns), None)
        if "time_s" not in columns or speed_column is None:
            raise RecordingError(f"{path}:1: expected a header with time_s and speed_kmh (or speed_mps), "
                                 f"got {','.join(columns) or 'nothing'}")
        factor = 3.6 if speed_column == "speed_mps" else 1.0
        times, speeds = [], []
        for line, row in enumerate(reader, start=2):
            try:
                t, v = float(row["time_s"]), float(row[speed_column]) * factor
            except (TypeError, ValueError):
                raise RecordingError(f"{path}:{line}: expected numbers in time_s and {speed_column}, "
                                     f"got {row.get('time_s')!r}, {row.get(speed_column)!r}") from None
            if not (math.isfinite(t) and math.isfinite(v)) or v < 0:
                raise RecordingError(f"{path}:{line}: expected a finite time and a speed ≥ 0, got {t}, {v}")
            if times and t <= times[-1]:
                raise RecordingError(f"{path}:{line}: time_s {t} is not after the previous row's {times[-1]} "
                                     "(timestamps must increase)")
            if times and t - times[-1] > max_gap:
                raise RecordingError(f"{path}:{line}: a gap of {t - times[-1]:.3f} s since the previous row "
                                     f"(at most {max_gap} s)")
            times.append(t)
            speeds.append(v)
    if len(times) < 2:
        raise RecordingError(f"{path}: expected at least two rows of readings, got {len(times)}")
    return SpeedLog(np.array(times), np.array(speeds))


EARTH_RADIUS_M = 6_371_008.8
"""The Earth's mean radius (IUGG, metres): the sphere of the haversine formula."""


def haversine_distance(lat1, lon1, lat2, lon2) -> np.ndarray:
    """Great-circle distance (m) between points given in degrees, on a sphere of :data:`EARTH_RADIUS_M`:
    ``d = 2R·asin(√(sin²(Δφ/2) + cos φ₁ cos φ₂ sin²(Δλ/2)))`` (numpy arrays or numbers, broadcast)."""
    phi1, phi2 = np.radians(lat1), np.radians(lat2)
    a = np.sin((phi2 - phi1) / 2) ** 2 + np.cos(phi1) * np.cos(phi2) * np.sin(np.radians(lon2 - lon1) / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


def _gpx_fixes(path: Path) -> list[tuple[int, float, float, float]]:
    """(line, seconds from the first point, latitude, longitude) of a GPX file's track points."""
    import datetime
    import xml.etree.ElementTree as ElementTree

    try:
        tree = ElementTree.parse(path)
    except ElementTree.ParseError as error:
        raise RecordingError(f"{path}:{error.position[0]}: not a GPX (XML) file: {error}") from None
    points = [e for e in tree.iter() if e.tag.rsplit("}", 1)[-1] == "trkpt"]
    fixes, start = [], None
    for number, point in enumerate(points, start=1):
        where = f"{path}: track point {number}"
        stamp = next((e.text for e in point if e.tag.rsplit("}", 1)[-1] == "time"), None)
        try:
            lat, lon = float(point.get("lat")), float(point.get("lon"))
            when = datetime.datetime.fromisoformat((stamp or "").strip().replace("Z", "+00:00")).timestamp()
        except (TypeError, ValueError):
            raise RecordingError(f"{where}: expected lat, lon attributes and an ISO 8601 <time>, got "
                                 f"{point.get('lat')!r}, {point.get('lon')!r}, {stamp!r}") from None
        start = when if start is None else start
        fixes.append((number, when - start, lat, lon))
    return fixes


def _csv_fixes(path: Path) -> list[tuple[int, float, float, float]]:
    """(line, time_s, latitude, longitude) of a GPS CSV with a header time_s,latitude,longitude."""
    with path.open(newline="", encoding="utf-8") as file:
        reader = csv.DictReader(file)
        columns = [c.strip() for c in (reader.fieldnames or [])]
        reader.fieldnames = columns
        if not {"time_s", "latitude", "longitude"} <= set(columns):
            raise RecordingError(f"{path}:1: expected a header with time_s, latitude and longitude, "
                                 f"got {','.join(columns) or 'nothing'}")
        fixes = []
        for line, row in enumerate(reader, start=2):
            try:
                fixes.append((line, float(row["time_s"]), float(row["latitude"]), float(row["longitude"])))
            except (TypeError, ValueError):
                raise RecordingError(f"{path}:{line}: expected numbers in time_s, latitude and longitude, got "
                                     f"{row.get('time_s')!r}, {row.get('latitude')!r}, {row.get('longitude')!r}")\
                    from None
    return fixes


def read_gps_track(path, max_gap: float = 2.0) -> SpeedLog:
    """The speed of a GPS track: the haversine distance between consecutive fixes over their time step.

    A CSV with a header ``time_s,latitude,longitude`` (seconds from the first frame, degrees), or a GPX file
    (``<trkpt lat= lon=><time>``; its first point is the first frame, time 0). Fix ``j`` and ``j + 1`` give
    the mean speed ``v_j = d(j, j+1) / (t_{j+1} − t_j)`` of that interval, placed at its middle; the log
    holds those (and the first and last intervals' speeds at the first and last fix), and ``SpeedLog.at``
    interpolates them at the frames. No smoothing: a noisy receiver gives a noisy speed.

    Raises:
        RecordingError: naming the file and the line (CSV) or track point (GPX): a missing column, a value
            that is not a number, a latitude outside ±90° or longitude outside ±180°, a time not after the
            previous one, a gap longer than ``max_gap`` seconds, fewer than two fixes.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such GPS file")
    gpx = path.suffix.lower() == ".gpx"
    fixes = _gpx_fixes(path) if gpx else _csv_fixes(path)
    for k, (line, t, lat, lon) in enumerate(fixes):
        where = f"{path}: track point {line}" if gpx else f"{path}:{line}"
        if not (math.isfinite(t) and abs(lat) <= 90 and abs(lon) <= 180):
            raise RecordingError(f"{where}: expected a finite time, latitude in [−90, 90] and longitude in "
                                 f"[−180, 180] degrees, got {t}, {lat}, {lon}")
        if k and t <= fixes[k - 1][1]:
            raise RecordingError(f"{where}: time {t} is not after the previous fix's {fixes[k - 1][1]} "
                                 "(timestamps must increase)")
        if k and t - fixes[k - 1][1] > max_gap:
            raise RecordingError(f"{where}: a gap of {t - fixes[k - 1][1]:.3f} s since the previous fix "
                                 f"(at most {max_gap} s)")
    if len(fixes) < 2:
        raise RecordingError(f"{path}: expected at least two GPS fixes, got {len(fixes)}")
    _, t, lat, lon = (np.array(column, dtype=np.float64) for column in zip(*fixes))
    speed = haversine_distance(lat[:-1], lon[:-1], lat[1:], lon[1:]) / np.diff(t) * 3.6  # km/h per interval
    times = np.r_[t[0], 0.5 * (t[:-1] + t[1:]), t[-1]]
    return SpeedLog(times, np.r_[speed[0], speed, speed[-1]])


def _video_frames(path: Path):
    """(count or None, fps, iterator of BGR frames) of a video, decoded by OpenCV's VideoCapture."""
    if not path.is_file():
        raise RecordingError(f"{path}: no such video file")
    capture = cv2.VideoCapture(str(path))
    first = capture.read() if capture.isOpened() else (False, None)
    if not first[0]:
        capture.release()
        raise RecordingError(f"{path}: unreadable video (OpenCV's VideoCapture could not decode a frame)")
    fps = capture.get(cv2.CAP_PROP_FPS)
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) or None

    def frames():
        try:
            yield first[1]
            while True:
                ok, frame = capture.read()
                if not ok:
                    return
                yield frame
        finally:
            capture.release()

    if not (fps and math.isfinite(fps) and fps > 0):
        raise RecordingError(f"{path}: the video states no frame rate; pass fps")
    return count, float(fps), frames()


def _folder_frames(folder: Path):
    """(count, iterator of (path, BGR frame)) of the images in a folder, in name order."""
    if not folder.is_dir():
        raise RecordingError(f"{folder}: no such folder of frames")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in FRAME_SUFFIXES)
    if not paths:
        raise RecordingError(f"{folder}: no image files ({', '.join(FRAME_SUFFIXES)})")

    def frames():
        for path in paths:
            frame = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if frame is None:
                raise RecordingError(f"{path}: unreadable image")
            yield path, frame

    return len(paths), frames()


def still_looking_pairs(names: Sequence[str], differences: Sequence[float], fraction: float = 0.2) -> list[str]:
    """The samples whose two images hardly differ: with no speed log, the pairs where the car probably stood.

    A pair's difference is its mean absolute image difference (grey levels); a camera's sensor noise gives
    every pair a floor, the smallest difference seen. A pair looks still when it is within ``fraction`` of
    the way from that floor to the recording's median, and under half the median (so that in a recording
    where the car never stops, the slowest pairs are not taken for standing ones).
    """
    if not differences:
        return []
    floor, median = float(np.min(differences)), float(np.median(differences))
    threshold = min(floor + fraction * (median - floor), 0.5 * median)
    return [name for name, difference in zip(names, differences) if difference <= threshold and difference < median]


# %% [markdown]
# The check: a speed log that stops, then drives, interpolated at 30 frames per second; and each mistake a
# log can hold is refused with the file and its line.

# %%
from syndist.recording import read_speed_log

log_path = folder / "speed.csv"
readings = [(0.0, 0.0), (0.1, 0.0), (0.2, 12.0), (0.35, 30.0), (0.5, 30.0)]
log_path.write_text("time_s,speed_kmh\n" + "".join(f"{t},{v}\n" for t, v in readings), encoding="utf-8")
log = read_speed_log(log_path)
frame_times = np.arange(16) / 30
frame_speeds = log.at(frame_times, log_path)
compare("speed at 0.15 s, halfway from 0 to 12 km/h", torch.tensor(log.at(np.array([0.15]), log_path)),
        torch.tensor([6.0], dtype=torch.float64), atol=1e-12, rtol=0)

mistakes = {"time_s,speed\n0,1\n0.1,1\n": ":1:", "time_s,speed_kmh\n0,1\n0.1,x\n": ":3:",
            "time_s,speed_kmh\n0,1\n0.1,-1\n": ":3:", "time_s,speed_kmh\n0,1\n0,1\n": ":3:",
            "time_s,speed_kmh\n0,1\n0.9,1\n": ":3:", "time_s,speed_kmh\n0,1\n": "at least two rows"}
for number, (content, where) in enumerate(mistakes.items()):
    bad = folder / f"bad{number}.csv"
    bad.write_text(content, encoding="utf-8")
    try:
        read_speed_log(bad)
        message = ""
    except RecordingError as error:
        message = str(error)
    print(message)
    check(message.startswith(str(bad)) and where in message, f"a bad log ({content.splitlines()[-1]!r}) is refused")

# %%
#| echo: false
fig, ax = plt.subplots(figsize=(8, 3.2))
ax.plot(log.time, log.speed_kmh, "o-", color="0.5", label="speed log (readings)")
ax.plot(frame_times, frame_speeds, "x", color="tab:blue", ms=7, label="interpolated at the frames (30 fps)")
still = frame_speeds < 1.0
ax.plot(frame_times[still], frame_speeds[still], "s", mfc="none", color="tab:red", ms=10,
        label="below 1 km/h: the car stands")
ax.set(xlabel="time from the first frame (s)", ylabel="speed (km/h)",
       title="what the import writes into each frame's vehicle file")
ax.legend(fontsize=8)
plt.tight_layout()
plt.show()

# %% [markdown]
# The GPS track's check, a closed form: a car driving north along a meridian at 12.5 m/s (45 km/h), one fix
# every 0.2 s, is at latitude $\varphi_0 + vt/R$; its speed at every frame must be 45 km/h.

# %%
from syndist.recording import read_gps_track

gps_path = folder / "gps.csv"
fixes = [f"{t:.1f},{48.0 + math.degrees(12.5 * t / 6_371_008.8):.12f},11.5" for t in np.arange(0, 1.01, 0.2)]
gps_path.write_text("time_s,latitude,longitude\n" + "\n".join(fixes) + "\n", encoding="utf-8")
gps_speeds = read_gps_track(gps_path).at(frame_times[frame_times <= 1.0], gps_path)
print(f"speeds from the GPS track at {len(gps_speeds)} frames: {gps_speeds.min():.6f} to {gps_speeds.max():.6f} km/h")
compare("speed from a meridian track at 12.5 m/s (km/h)", torch.from_numpy(gps_speeds),
        torch.full((len(gps_speeds),), 45.0, dtype=torch.float64), atol=0, rtol=1e-6)

# %% [markdown]
# ## 3 · The ONNX export's plumbing
#
# The inference network that chapter 11 exports (the encoder and the two decoders) has two layers of this
# course's own: the local self-attention of chapter 05 and the pixel-adaptive convolution of chapter 06.
# Their fast forms are `torch.autograd.Function`s that loop over the $k^2$ offsets and write into slices of
# preallocated buffers, which is what makes them frugal in memory on a training step; traced for ONNX,
# every slice and every in-place write becomes nodes of its own, dozens of them per layer and offset loop,
# which the exporter has to trace and the runtime to schedule one by one. So the export swaps in forms made
# of standard operators only (`exportable_layers`), with the same values:
#
# - attention: its **reference form** `LocalSelfAttention.forward_unfold` (`unfold`, multiply, `softmax`,
#   sum). It sits at strides 16 and 32, where its $k^2 = 49$ copies of keys and values are small;
# - PAC: not its reference form, whose `unfold` makes 9 copies of the input and of the guide at up to full
#   resolution, but **$k^2$ shifted 1×1 convolutions**,
#   $x'_{ij} = B + \sum_r K(F_{ij}, F_{ij+r})\,(W_r x)_{ij+r}$, each offset $r$ a slice of the zero-padded
#   input, one output-sized term at a time.
#
# The exporter is PyTorch's own, `torch.onnx.export` with `dynamo=True` (it needs the `onnx` and
# `onnxscript` packages: the `onnx` extra); the model is exported for one input size. `load_network` gives
# `syndist export-onnx --checkpoint` its network: from a checkpoint that `syndist train` wrote (the network
# built from the run's own configuration), or a `SynDistNet` with the weights of a file saved by
# `torch.save(model.state_dict(), path)` (`load_state_dict_file`).

# %%
#| export onnx_export
"""SynDistNet in ONNX (chapter 11, appendix I): the attention and pixel-adaptive layers in standard operators,
the export (``syndist export-onnx``), and the network of a training checkpoint or a state dict."""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from contextlib import contextmanager
from functools import partial
from pathlib import Path

import torch

from syndist.validation import check_size


def pixel_adaptive_conv2d_shifted(x: torch.Tensor, guide: torch.Tensor, weight: torch.Tensor,
                                  bias: torch.Tensor | None, sigma) -> torch.Tensor:
    """Pixel-adaptive convolution as k² shifted 1×1 convolutions: the form that exports to ONNX.

    ``x'_ij = B + Σ_r K(F_ij, F_{ij+r}) · (W_r x)_{ij+r}`` with ``K = exp(−½ ‖F_ij − F_{ij+r}‖² / σ²)``, each
    offset ``r`` a slice of the zero-padded input and guide (zero padding: a neighbour outside the image
    contributes nothing), ``W_r x`` a 1×1 convolution; the centre tap has K = 1. The same values as
    ``syndist.models.pac.pixel_adaptive_conv2d_reference`` without its k² copies of ``x`` and of the guide:
    only standard operators (Pad, Slice, Conv, Sub, Mul, ReduceSum, Exp, Add), one ``B×O×H×W`` term at a time.

    Args:
        x: B×C×H×W; guide: B×D×H×W; weight: O×C×k×k (k odd); bias: O or None; sigma: σ > 0.

    Returns:
        B×O×H×W.
    """
    from syndist.models.pac import check_pac_inputs

    sigma = check_pac_inputs(x, guide, weight, bias, sigma)
    H, W = x.shape[-2:]
    k = weight.shape[-1]
    p = k // 2
    x_padded = torch.nn.functional.pad(x, (p, p, p, p))
    guide_padded = torch.nn.functional.pad(guide, (p, p, p, p))
    scale = -0.5 / sigma**2
    out = torch.nn.functional.conv2d(x, weight[:, :, p : p + 1, p : p + 1], bias)  # the centre tap, K = 1
    for dy in range(k):
        for dx in range(k):
            if (dy, dx) == (p, p):
                continue
            shifted = torch.nn.functional.conv2d(x_padded[:, :, dy : dy + H, dx : dx + W],
                                                 weight[:, :, dy : dy + 1, dx : dx + 1])  # (W_r x) at ij + r
            distance = (guide_padded[:, :, dy : dy + H, dx : dx + W] - guide).pow(2).sum(1, keepdim=True)
            out = out + shifted * torch.exp(scale * distance)  # B×O×H×W += K^r ⊙ W_r x^r
    return out


def _pac_shifted_forward(module, x: torch.Tensor, guide: torch.Tensor) -> torch.Tensor:
    return pixel_adaptive_conv2d_shifted(x, guide, module.weight, module.bias, module.sigma)


@contextmanager
def exportable_layers(model: torch.nn.Module):
    """Inside the ``with`` block, run every ``LocalSelfAttention`` of ``model`` through its reference
    (``unfold``) form and every ``PixelAdaptiveConv2d`` through :func:`pixel_adaptive_conv2d_shifted`: the
    same values, in standard operators only."""
    from syndist.models.attention import LocalSelfAttention
    from syndist.models.pac import PixelAdaptiveConv2d

    swapped = []
    for module in model.modules():
        if isinstance(module, LocalSelfAttention):
            module.forward = module.forward_unfold
        elif isinstance(module, PixelAdaptiveConv2d):
            module.forward = partial(_pac_shifted_forward, module)
        else:
            continue
        swapped.append(module)
    try:
        yield model
    finally:
        for module in swapped:
            del module.forward  # the instance attribute: the class's fast forward is back


class InferenceNetwork(torch.nn.Module):
    """SynDistNet for deployment: ``image`` B×3×H×W in [0, 1] → (``distance`` B×1×H×W metres, ``semantic``
    B×S×H×W logits), or the distance alone for a network without a semantic head."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor):
        out = self.model(image)
        if "semantic" in out:
            return out["distance"], out["semantic"]
        return (out["distance"],)


def export_onnx(model: torch.nn.Module, path, width: int = 512, height: int = 256, opset: int = 18) -> Path:
    """Export SynDistNet's inference network (distance and semantics) to ONNX for ``width``×``height`` images.

    The attention and pixel-adaptive layers run in exportable forms (:func:`exportable_layers`); the model
    is put in eval mode for the export and given back in the mode it had. Inputs: ``image`` 1×3×H×W float32 in
    [0, 1]; outputs: ``distance`` 1×1×H×W metres and ``semantic`` 1×S×H×W logits.

    Args:
        model: a ``syndist.models.syndistnet.SynDistNet`` (with a distance head).
        path: the ``.onnx`` file to write.
        width, height: the input size, multiples of 32 (the encoder's stride).
        opset: the ONNX operator set.

    Raises:
        ImportError: ``onnx`` or ``onnxscript`` is missing (``pip install 'syndist[onnx]'``).
    """
    for name, value in (("width", width), ("height", height)):
        if check_size(name, value) % 32:
            raise ValueError(f"{name}: expected a multiple of 32 (the encoder's stride), got {value}")
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ModuleNotFoundError as error:
        raise ImportError(f"export_onnx needs the {error.name} package: pip install 'syndist[onnx]'") from None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    network = InferenceNetwork(model)
    outputs = ["distance", "semantic"] if getattr(model, "semantic_decoder", None) is not None else ["distance"]
    image = torch.rand(1, 3 * model.config.in_frames, height, width, generator=torch.Generator().manual_seed(0))
    training = model.training
    model.eval()
    try:
        # the exporter prints its progress and logs notes on optional packages it does not need here
        registration = logging.getLogger("torch.onnx._internal.exporter._registration")
        level = registration.level
        registration.setLevel(logging.ERROR)
        with exportable_layers(model), torch.no_grad(), warnings.catch_warnings(), \
                contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            program = torch.onnx.export(network, (image,), dynamo=True, input_names=["image"],
                                        output_names=outputs, opset_version=opset, verbose=False)
        registration.setLevel(level)
        program.save(str(path))
    finally:
        model.train(training)
    return path


def load_state_dict_file(path, config=None) -> torch.nn.Module:
    """A ``SynDistNet(config)`` with the weights of a file saved by ``torch.save(model.state_dict(), path)``
    (a dict holding that state dict under ``"model"`` is accepted too).

    Raises:
        FileNotFoundError: no such file. ValueError: naming the file: not a state dict of this configuration.
    """
    from syndist.models.syndistnet import SynDistNet

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such weights file")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and isinstance(state.get("model"), dict):
        state = state["model"]
    model = SynDistNet(config)
    try:
        model.load_state_dict(state)
    except (RuntimeError, TypeError, AttributeError) as error:
        from syndist.validation import weights_mismatch

        tensors = isinstance(state, dict) and all(isinstance(v, torch.Tensor) for v in state.values())
        what = weights_mismatch(model, state) if tensors else ""
        raise ValueError(f"{path}: not a state dict of SynDistNet({model.config}): {what or error}") from None
    return model


def load_network(path, config=None):
    """The network of ``path``, whichever of the two files it is: a checkpoint written by ``syndist train``
    (``syndist.train.save_checkpoint``; its own configuration builds the network and ``config`` is not used),
    or a state dict saved by ``torch.save(model.state_dict(), path)`` (a ``SynDistNet(config)``, see
    :func:`load_state_dict_file`).

    Returns:
        (model in eval mode, the run's ``TrainConfig`` for a training checkpoint or None for a state dict).

    Raises:
        FileNotFoundError: no such file. ValueError: naming the file: unreadable, or weights of another
            configuration. ``syndist.checkpoint.CheckpointError``: a training checkpoint of another format version.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint or weights file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - a truncated zip, a pickle, a text file: one clear message
        raise ValueError(f"{path}: not a file written by torch.save ({type(error).__name__})") from None
    if isinstance(state, dict) and state.get("format") == "syndist-checkpoint":
        from syndist.checkpoint import load_model

        return load_model(path)
    return load_state_dict_file(path, config).eval(), None


# %% [markdown]
# The check: the shifted form of the pixel-adaptive convolution against its reference (`unfold`) form of
# chapter 06, and `exportable_layers` swapping both layers of a SynDistNet for the ``with`` block only, with
# the same outputs inside it as outside.

# %%
from syndist.onnx_export import exportable_layers, pixel_adaptive_conv2d_shifted
from syndist.models.attention import LocalSelfAttention
from syndist.models.pac import PixelAdaptiveConv2d, pixel_adaptive_conv2d_reference
from syndist.models.syndistnet import SynDistNet

generator = torch.Generator().manual_seed(0)
x, guide = torch.randn(2, 6, 9, 13, generator=generator), torch.randn(2, 4, 9, 13, generator=generator)
weight, bias = torch.randn(5, 6, 3, 3, generator=generator), torch.randn(5, generator=generator)
compare("shifted PAC against the unfold PAC", pixel_adaptive_conv2d_shifted(x, guide, weight, bias, 0.7),
        pixel_adaptive_conv2d_reference(x, guide, weight, bias, 0.7), atol=1e-5, rtol=1e-5)

torch.manual_seed(0)
network = SynDistNet().eval()
image = torch.rand(1, 3, 64, 128, generator=generator)
layers = [m for m in network.modules() if isinstance(m, (LocalSelfAttention, PixelAdaptiveConv2d))]
with torch.no_grad():
    fast = network(image)
    with exportable_layers(network):
        swapped = sum("forward" in m.__dict__ for m in layers)
        exportable = network(image)
print(f"{len(layers)} layers swapped inside the block: {swapped}; after it: "
      f"{sum('forward' in m.__dict__ for m in layers)}")
check(swapped == len(layers) > 0, "every attention and PAC layer runs its exportable form inside the block")
check(not any("forward" in m.__dict__ for m in layers), "and its fast form again after it")
for name in fast:
    compare(f"{name}: exportable layers against the fast ones", exportable[name], fast[name], atol=1e-4, rtol=1e-4)

# %% [markdown]
# ## 4 · Predictions out: a point cloud per frame and a video
#
# `syndist predict` (chapter 09) writes a distance and a segmentation image per input. For a camera of the
# reader's own it also writes what chapter 11 builds: with `--point-clouds`, one coloured PLY per frame, the
# points $\mathbf{X}_p = D_p\,\mathbf{r}_p$ of the predicted distance through the camera model, in the camera
# or (`--frame vehicle`) the vehicle frame; and for a video input, a video of the predictions (the frame, the
# distance and, for a network with a semantic head, the segmentation side by side), decoded with OpenCV's
# `VideoCapture` and written with its `VideoWriter` (`mp4v`).
#
# The camera of a prediction is the calibration's camera taken through what the network's input went
# through: WoodScape's ego-vehicle crop when the run cropped and the image's name ends in a WoodScape
# camera (as `syndist.predict.predict_images` does), then the resize to the run's size (`FisheyeCamera.crop`
# and `.resize`). The calibration is a file (`--calibration`: OpenCV's FileStorage, or a WoodScape JSON),
# or, for the images of a WoodScape-layout folder (what `syndist import` writes), each image's own
# `calibration_data/calibration/NAME.json`.

# %%
#| export predict
# Predictions for a camera of one's own (``syndist predict``): a point cloud per frame and a video of a video's
# predictions, through the calibration cropped and resized like the network's input.
import json
from dataclasses import dataclass

from syndist.camera import FisheyeCamera
from syndist.deploy import FRAMES, point_cloud, write_ply
from syndist.recording import RecordingError, _video_frames
from syndist.writers import write_png

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm")
"""File suffixes that ``syndist predict`` reads as a video."""


def read_camera_file(path, max_error: float = 1.0) -> FisheyeCamera:
    """A fisheye camera from a calibration file: a WoodScape JSON (an ``intrinsic`` object) or an OpenCV
    fisheye calibration (``cv2.FileStorage`` YAML, XML or JSON, see ``read_opencv_fisheye``)."""
    path = Path(path)
    if path.suffix.lower() == ".json" and path.is_file():
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError):
            data = None
        if isinstance(data, dict) and "intrinsic" in data:
            return FisheyeCamera.from_woodscape(path)
    return FisheyeCamera.from_opencv_file(path, max_error=max_error)


def prediction_camera(camera: FisheyeCamera, config, name: str) -> FisheyeCamera:
    """The camera of the network's output for an image called ``name`` seen by ``camera``: the run's crop
    (see :func:`_input_crop`), then the resize to ``config.data.width``×``config.data.height``."""
    box = _input_crop(name, config, camera.width, camera.height)
    if box is not None:
        camera = camera.crop(*box)
    return camera.resize(config.data.width, config.data.height)


def _camera_of(name: str, source: Path, calibration, cache: dict) -> FisheyeCamera:
    """The camera of an input: the ``calibration`` file, else a WoodScape folder's JSON beside the image."""
    if calibration is not None:
        path = Path(calibration)
    elif source.parent.name in ("rgb_images", "previous_images"):
        path = source.parent.parent / "calibration_data" / "calibration" / f"{name.removesuffix('_prev')}.json"
        if not path.is_file():
            raise RecordingError(f"{source}: no calibration for the point cloud: {path} does not exist "
                                 "(pass calibration)")
    else:
        raise RecordingError(f"{source}: no calibration for the point cloud (pass calibration: an OpenCV "
                             "FileStorage file or a WoodScape JSON)")
    if path not in cache:
        cache[path] = read_camera_file(path)
    return cache[path]


@dataclass(frozen=True)
class PredictionSummary:
    """What :func:`predict_recording` wrote: ``frames`` predictions, the ``files`` (PNG, PLY), the ``video``."""

    frames: int
    files: tuple[Path, ...]
    video: Path | None


@torch.no_grad()
def predict_recording(checkpoint, out, images=None, video=None, calibration=None, point_clouds: bool = True,
                      frame: str = "camera", video_out=None, write_video: bool = True, max_distance: float = 40.0,
                      device: str = "cpu", progress: bool = True) -> PredictionSummary:
    """Predict every frame of a video or every image of a list; write point clouds and a video of it.

    Per image ``NAME.png``: ``NAME_distance.png``, ``NAME_distance_raw.png``, ``NAME_semantic.png`` (as
    ``syndist.predict.predict_images``) and, with ``point_clouds``, ``NAME.ply``. Per frame ``i`` of a video
    ``NAME.mp4``: with ``point_clouds``, ``NAME_{i:05d}.ply``; and the video ``NAME_predictions.mp4`` (or
    ``video_out``): the network's input, its distance (and segmentation) side by side, at the video's rate.
    A point cloud holds the pixels with a prediction inside the lens's field of view: ``rays × distance``
    (:func:`point_cloud`), coloured by the input.

    Args:
        checkpoint: a checkpoint written by ``syndist train``.
        out: output folder.
        images: image files (PNG); or video: a video file (exactly one of the two).
        calibration: the camera at the inputs' size (:func:`read_camera_file`); for images in a WoodScape
            folder's ``rgb_images``, default: each image's ``calibration_data/calibration`` JSON.
        point_clouds: write a PLY per frame. frame: ``"camera"`` or ``"vehicle"`` (needs the extrinsic).
        video_out, write_video: the predictions' video (video input only).

    Raises:
        RecordingError, ValueError: naming the file: an unreadable video, a frame of another size than the
            calibration, no calibration, a vehicle frame without an extrinsic.
    """
    from tqdm import tqdm

    from syndist.checkpoint import load_model
    from syndist.data import read_png

    if (images is None) == (video is None):
        raise ValueError("images, video: expected exactly one of a list of images and a video file")
    if frame not in FRAMES:
        raise ValueError(f"frame: expected one of {', '.join(FRAMES)}, got {frame!r}")
    model, config = load_model(checkpoint, device)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if video is not None:
        source = Path(video)
        count, fps, decoded = _video_frames(source)
        stream = ((f"{source.stem}_{i:05d}", source, frame_bgr[..., ::-1]) for i, frame_bgr in enumerate(decoded))
    else:
        count, fps = len(images), None
        stream = ((Path(p).stem, Path(p), read_png(Path(p), cv2.IMREAD_COLOR)) for p in images)
    written, cameras, writer, video_path, n = [], {}, None, None, 0
    try:
        for name, where, rgb in tqdm(stream, total=count, desc="syndist predict", unit="frame",
                                     disable=not progress):
            n += 1
            image = network_input(rgb, name, config)
            result = model(image.to(device))
            pictures = prediction_images(result, max_distance)
            if video is None:
                for suffix, picture in pictures.items():
                    target = out / f"{name}_{suffix}.png"
                    write_png(target, picture, compression=3)
                    written.append(target)
            elif write_video:
                panel = np.concatenate([(image[0].permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)]
                                       + [pictures[k] for k in ("distance", "semantic") if k in pictures], axis=1)
                if writer is None:
                    video_path = Path(video_out) if video_out is not None else out / f"{source.stem}_predictions.mp4"
                    video_path.parent.mkdir(parents=True, exist_ok=True)
                    writer = cv2.VideoWriter(str(video_path), cv2.VideoWriter_fourcc(*"mp4v"), fps,
                                             (panel.shape[1], panel.shape[0]))
                    if not writer.isOpened():
                        raise OSError(f"{video_path}: OpenCV's VideoWriter could not open it (mp4v)")
                writer.write(np.ascontiguousarray(panel[..., ::-1]))
            if point_clouds and "distance" in result:
                full = _camera_of(name, where, calibration, cameras)
                if (full.width, full.height) != (rgb.shape[1], rgb.shape[0]):
                    raise RecordingError(f"{where}: the image is {rgb.shape[1]}×{rgb.shape[0]}, the calibration "
                                         f"is for {full.width}×{full.height}")
                if frame == "vehicle" and torch.equal(full.extrinsic[0], torch.eye(4, dtype=full.extrinsic.dtype)):
                    raise RecordingError(f"{where}: frame='vehicle' needs the camera → vehicle extrinsic, and the "
                                         "calibration has none (identity)")
                camera = prediction_camera(full, config, name)
                distance = result["distance"].cpu().to(camera.k.dtype)
                points, colours, valid = point_cloud(distance, camera, image.to(distance.dtype), frame)
                target = write_ply(out / f"{name}.ply", points[0][:, valid[0]], colours[0][:, valid[0]])
                written.append(target)
    finally:
        if writer is not None:
            writer.release()
    if video_path is not None:
        written.append(video_path)
    return PredictionSummary(n, tuple(written), video_path)


# %% [markdown]
# The check: a network with random weights stands in for a trained one (the geometry does not care); its
# prediction for a frame of a short synthetic video becomes a PLY whose points, read back, are the
# camera's rays times the predicted distance, and the video of the predictions has the input's frames.

# %%
from syndist.predict import predict_recording
from syndist.models.syndistnet import SynDistNetConfig
from syndist.world.renderer import World, render
from syndist.world.rig import FRAME_INTERVAL
from syndist.woodscape import woodscape_camera
from syndist.config import TrainConfig, config_to_dict
from syndist.checkpoint import save_checkpoint
from syndist.checkpoint import load_model

# a checkpoint in the trainer's format, holding an untrained distance-only network at 64×64
config = TrainConfig(data=dataclasses.replace(TrainConfig().data, width=64, height=64, crop=False),
                     model=SynDistNetConfig(use_attention=False, use_semantic_head=False,
                                            use_semantic_guidance=False))
torch.manual_seed(0)
untrained = SynDistNet(config.model)
checkpoint = save_checkpoint(folder / "step_0000000.pt", {"config": config_to_dict(config), "objective": {
    f"network.{key}": value for key, value in untrained.state_dict().items()}})

camera = woodscape_camera("FV", 128, 96)
world = World.generate(seed=2, duration=1.0, speed_kmh=30.0)
writer = cv2.VideoWriter(str(folder / "drive.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (128, 96))
for i in range(3):
    rgb = render(world, camera, 0.3 + i * FRAME_INTERVAL, supersample=1).image[0].permute(1, 2, 0).numpy()
    writer.write(np.ascontiguousarray((rgb * 255 + 0.5).astype(np.uint8)[..., ::-1]))
writer.release()
K_camera, D_camera, _ = camera.to_opencv_fisheye()
write_opencv_fisheye(folder / "drive.yaml", K_camera, D_camera, 128, 96, camera.extrinsic[0].numpy())
summary = predict_recording(checkpoint, folder / "predicted", video=folder / "drive.mp4",
                            calibration=folder / "drive.yaml", frame="vehicle", progress=False)
print(f"{summary.frames} frames: {', '.join(p.name for p in summary.files)}")

# the first frame again, by hand: the decoded frame, resized, through the network; rays × distance
capture = cv2.VideoCapture(str(folder / "drive.mp4"))
first = cv2.resize(capture.read()[1][..., ::-1], (64, 64), interpolation=cv2.INTER_AREA)
capture.release()
network_, _ = load_model(checkpoint)
with torch.no_grad():
    distance = network_(torch.from_numpy(np.ascontiguousarray(first)).permute(2, 0, 1)[None].float() / 255)["distance"]
small = FisheyeCamera.from_opencv_file(folder / "drive.yaml").resize(64, 64)
inside = small.fov_mask().reshape(-1)
rays = small.rays().reshape(3, -1)
expected = small.extrinsic[0, :3, :3] @ (rays * distance.reshape(1, -1)) + small.extrinsic[0, :3, 3:]
header, body = (folder / "predicted" / "drive_00000.ply").read_bytes().split(b"end_header\n", 1)
vertices = np.frombuffer(body, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"),
                                      ("b", "u1")])
check(len(vertices) == int(inside.sum()), "one point per pixel inside the lens's field of view")
compare("PLY points against rays × predicted distance (vehicle frame, m)",
        torch.from_numpy(np.stack([vertices["x"], vertices["y"], vertices["z"]]).astype(np.float32)),
        expected[:, inside], atol=1e-4, rtol=1e-5)
capture = cv2.VideoCapture(str(summary.video))
count, panel = 0, None
while (grabbed := capture.read())[0]:
    count, panel = count + 1, grabbed[1]
capture.release()
check(count == 3 and panel.shape == (64, 128, 3), "the video: 3 frames of input | distance, 128×64")

# %%
#| echo: false
fig, ax = plt.subplots(figsize=(7, 2.6))
ax.imshow(panel[..., ::-1])
ax.set(title="the last frame of drive_predictions.mp4: the network's input and its distance (untrained)")
ax.axis("off")
plt.tight_layout()
plt.show()

# %% [markdown]
# The point clouds of chapter 11 make the module `syndist.deploy`; the recording import, the ONNX export and the
# predictions of this appendix make `syndist.recording`, `syndist.onnx_export` and `syndist.predict`. Names
# that `syndist.deploy` held in earlier versions still answer there, with a `DeprecationWarning` saying where
# they went ([appendix F](f_training_machinery.py), §8).

# %%
#| export deploy
from syndist.moved import moved_names

__getattr__ = moved_names("syndist.deploy", {
    **dict.fromkeys(("NOMINAL_SPEED_KMH", "FRAME_SUFFIXES", "RecordingError", "ImportSummary", "still_looking_pairs",
                     "import_recording", "SpeedLog", "read_speed_log", "EARTH_RADIUS_M", "haversine_distance",
                     "read_gps_track"), "syndist.recording"),
    **dict.fromkeys(("pixel_adaptive_conv2d_shifted", "exportable_layers", "InferenceNetwork", "export_onnx",
                     "load_state_dict_file", "load_network"), "syndist.onnx_export"),
    **dict.fromkeys(("VIDEO_SUFFIXES", "read_camera_file", "prediction_camera", "network_input", "prediction_images",
                     "PredictionSummary", "predict_recording"), "syndist.predict"),
})

# %% [markdown]
# ## Summary
#
# - `read_opencv_fisheye` reads `cv2.FileStorage` calibrations (YAML, XML, JSON; OpenCV's and ROS's key
#   names), `write_opencv_fisheye` writes them; a missing key or a pinhole model is refused, naming the file
#   and the key.
# - `read_speed_log` checks a speed CSV line by line (header, numbers, speeds ≥ 0, increasing times, gaps);
#   `SpeedLog.at` interpolates it at the frames' times; `read_gps_track` gives the same log from a GPS track
#   (haversine distance over time); frames come from `VideoCapture` or a folder.
# - `exportable_layers` runs attention by `unfold` and PAC as $k^2$ shifted 1×1 convolutions, the same values
#   in standard operators; `export_onnx` exports under it with `torch.onnx.export(dynamo=True)`, and
#   `load_network` loads the network `syndist export-onnx --checkpoint` names: a training checkpoint or a
#   state dict.
# - `predict_recording` (`syndist predict --point-clouds`, or a video input) writes a coloured PLY per frame,
#   rays × predicted distance through the calibration cropped and resized like the network's input, and a
#   video of the predictions.
#
# ## References
#
# - OpenCV, `cv2.FileStorage` (YAML, XML and JSON persistence) and `cv2.fisheye` documentation.
# - ROS `sensor_msgs/CameraInfo` and `camera_calibration_parsers` (the `camera_matrix` and
#   `distortion_coefficients` names).
# - PyTorch's `torch.onnx.export` with `dynamo=True`; ONNX and ONNX Runtime documentation.
# - R. W. Sinnott, *Virtues of the Haversine*, Sky and Telescope 68(2), 1984 (the great-circle distance);
#   H. Moritz, *Geodetic Reference System 1980*, Journal of Geodesy 74, 2000 (the mean radius
#   R₁ = 6,371,008.8 m); the GPX 1.1 schema (topografix.com).
