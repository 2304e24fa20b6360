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
#    the frames' times), the frame readers (a video, a folder of images) and the writers;
# 3. the **ONNX export's plumbing**: the attention and pixel-adaptive layers swapped for forms made of
#    standard operators, the export itself, and loading a weights file for `syndist export-onnx`.
#
# They export into `syndist.camera` (1) and `syndist.deploy` (2, 3); the tests of `tests/test_deploy.py` and
# `tests/test_opencv_calibration.py` exercise each error path.

# %%
#| hide
import csv  # noqa: F401 (the exported cells below use these in the package)
import json  # noqa: F401
import math  # noqa: F401
import tempfile
import warnings  # noqa: F401
from dataclasses import dataclass
from pathlib import Path

import cv2
import matplotlib.pyplot as plt
import numpy as np
import torch

from syndist.camera import FisheyeCamera, LensFitError, _opencv_matrices
from syndist.deploy import FRAME_SUFFIXES, RecordingError
from syndist.grading import check, compare
from syndist.validation import check_size

torch.manual_seed(0)
folder = Path(tempfile.mkdtemp(prefix="syndist_appendix_i_"))

# %% [markdown]
# ## 1 · Calibration files
#
# `cv2.fisheye.calibrate` gives `K` and `D`; they are usually saved with `cv2.FileStorage` as YAML, XML or
# JSON. `read_opencv_fisheye` reads those (and ROS's `camera_matrix` / `distortion_coefficients` names),
# `write_opencv_fisheye` writes them, and `FisheyeCamera.from_opencv_file` does both steps; every error
# names the file and the key.

# %%
#| export camera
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
    matrix = node.mat()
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
            a matrix of the wrong size (for D: a count other than 4, which is cv2's pinhole model).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such calibration file")
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        opened = storage.isOpened()
    except cv2.error as error:
        raise ValueError(f"{path}: not an OpenCV FileStorage file (YAML, XML or JSON): {error.msg.strip()}") from None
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


def fisheye_from_opencv_file(cls, path, max_error: float = 1.0, dtype: torch.dtype = torch.float32,
                             device=None) -> "FisheyeCamera":  # noqa: UP037 (the class comes later in syndist.camera)
    """``FisheyeCamera.from_opencv_file(path)``: :func:`read_opencv_fisheye`, then
    :meth:`FisheyeCamera.from_opencv_fisheye` (errors name the file)."""
    calibration = read_opencv_fisheye(path)
    try:
        return cls.from_opencv_fisheye(calibration["K"], calibration["D"], calibration["width"],
                                       calibration["height"], calibration["extrinsic"], max_error, dtype, device)
    except LensFitError as error:
        raise LensFitError(f"{path}: {error}", error.report) from None


# %% [markdown]
# The check: a calibration written in each of the three formats reads back exactly, extrinsic included; a
# file in ROS's names reads too; and the two mistakes a reader is most likely to make, a missing key and
# OpenCV's *pinhole* distortion (five coefficients) instead of the fisheye's four, are refused with a
# message that names the file and the key.

# %%
from syndist.camera import read_opencv_fisheye, write_opencv_fisheye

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
# not cover. The **frames** come from OpenCV's `VideoCapture`, whose frame rate must be stated, or from a
# folder of images in name order. The **writers** raise an error naming the path rather than returning
# `False` as `cv2.imwrite` does.

# %%
#| export deploy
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


def _write_png(path: Path, array: np.ndarray) -> None:
    """Write a PNG (BGR or single-channel, as OpenCV holds it), or an OSError naming the path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), array, [cv2.IMWRITE_PNG_COMPRESSION, 3]):
        raise OSError(f"{path}: could not write the image")


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")


# %% [markdown]
# The check: a speed log that stops, then drives, interpolated at 30 frames per second; and each mistake a
# log can hold is refused with the file and its line.

# %%
from syndist.deploy import read_speed_log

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
# ## 3 · The ONNX export's plumbing
#
# The inference network that chapter 11 exports (the encoder and the two decoders) has two layers of this
# course's own: the local self-attention of chapter 05 and the pixel-adaptive convolution of chapter 06. Their fast forms are `torch.autograd.Function`s that loop over the $k^2$
# offsets and write into slices of preallocated buffers, which is what makes them frugal in memory on a
# training step; traced for ONNX, every write becomes nodes of its own, and the export does not finish in ten
# minutes. So the export swaps in forms made of standard operators only (`exportable_layers`), with the same
# values:
#
# - attention: its **reference form** `LocalSelfAttention.forward_unfold` (`unfold`, multiply, `softmax`,
#   sum). It sits at strides 16 and 32, where its $k^2 = 49$ copies of keys and values are small;
# - PAC: not its reference form, whose `unfold` makes 9 copies of the input and of the guide at up to full
#   resolution (it triples the network's time in PyTorch), but **$k^2$ shifted 1×1 convolutions**,
#   $x'_{ij} = B + \sum_r K(F_{ij}, F_{ij+r})\,(W_r x)_{ij+r}$, each offset $r$ a slice of the zero-padded
#   input, one output-sized term at a time.
#
# The exporter is PyTorch's own, `torch.onnx.export` with `dynamo=True` (it needs the `onnx` and
# `onnxscript` packages: the `onnx` extra); the model is exported for one input size. `load_state_dict_file`
# gives `syndist export-onnx --checkpoint` its network: a `SynDistNet` with the weights of a file saved by
# `torch.save(model.state_dict(), path)`.

# %%
#| export deploy
import contextlib
import io
import logging
from contextlib import contextmanager
from functools import partial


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
    from syndist.models.pac import _check_pac_inputs

    sigma = _check_pac_inputs(x, guide, weight, bias, sigma)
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
        raise ValueError(f"{path}: not a state dict of SynDistNet({model.config}): {error}") from None
    return model


# %% [markdown]
# The check: the shifted form of the pixel-adaptive convolution against its reference (`unfold`) form of
# chapter 06, and `exportable_layers` swapping both layers of a SynDistNet for the ``with`` block only, with
# the same outputs inside it as outside.

# %%
from syndist.deploy import exportable_layers, pixel_adaptive_conv2d_shifted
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
# ## Summary
#
# - `read_opencv_fisheye` reads `cv2.FileStorage` calibrations (YAML, XML, JSON; OpenCV's and ROS's key
#   names), `write_opencv_fisheye` writes them; a missing key or a pinhole model is refused, naming the file
#   and the key.
# - `read_speed_log` checks a speed CSV line by line (header, numbers, speeds ≥ 0, increasing times, gaps);
#   `SpeedLog.at` interpolates it at the frames' times; frames come from `VideoCapture` or a folder.
# - `exportable_layers` runs attention by `unfold` and PAC as $k^2$ shifted 1×1 convolutions, the same values
#   in standard operators; `export_onnx` exports under it with `torch.onnx.export(dynamo=True)`, and
#   `load_state_dict_file` loads the weights `syndist export-onnx --checkpoint` names.
#
# ## References
#
# - OpenCV, `cv2.FileStorage` (YAML, XML and JSON persistence) and `cv2.fisheye` documentation.
# - ROS `sensor_msgs/CameraInfo` and `camera_calibration_parsers` (the `camera_matrix` and
#   `distortion_coefficients` names).
# - PyTorch's `torch.onnx.export` with `dynamo=True`; ONNX and ONNX Runtime documentation.
