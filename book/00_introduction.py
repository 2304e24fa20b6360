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
# # 00 · Introduction: distance from a single fisheye camera
#
# A car's surround-view system has four fisheye cameras, one in the front bumper, one under each mirror,
# one at the back. Each sees almost 190° of the world. To park, to stop for a child stepping off the kerb, to
# merge, the car needs to know **how far away** everything in those images is. Lidar answers that, but it is
# expensive, sparse and absent from most cars; the cameras are already there.
#
# This course rebuilds **SynDistNet** (Ravi Kumar, Klingner, Yogamani, Milz, Fingscheidt and Mäder, WACV
# 2021), a network that learns to predict per-pixel distance from one fisheye image *without any distance
# labels*, by looking at consecutive video frames, and that is helped by a second task, semantic
# segmentation. Every chapter explains one piece, builds it, checks it, and exports it into the Python package
# `syndist`, so the code you read is the code you can train with.
#
# ## Why distance, and not depth
#
# A pinhole camera projects a point at depth $z$ (along the optical axis) to $u = f_x x/z + c_x$. Networks
# for pinhole cameras predict that depth $z$. A fisheye lens bends rays so that points at 90° and beyond
# the optical axis still reach the sensor: there, $z \le 0$ and "depth" stops making sense. The quantity that
# stays meaningful over the whole field of view is the **distance** along the ray, $\lVert \mathbf{X} \rVert$.
# SynDistNet predicts distance, and back-projects a pixel as $\mathbf{X} = D(p)\, \mathbf{r}(p)$ with a
# unit-norm ray $\mathbf{r}(p)$ from the lens model ([chapter 01](01_fisheye_geometry.py)).
#
# ## Why self-supervised
#
# Dense distance labels for fisheye video barely exist: WoodScape, the fisheye dataset the paper uses,
# publishes no distance ground truth. What every car *does* record is video and odometry. If the network's
# distance $D_t$ and a pose network's motion $T_{t\to t'}$ are right, the previous frame $I_{t'}$ can be
# warped into the current one:
#
# $$\hat I_{t'\to t}(p) = I_{t'}\big(\pi(T_{t\to t'}\, D_t(p)\, \mathbf{r}(p))\big),$$
#
# and the photometric difference between $I_t$ and $\hat I_{t'\to t}$ is a training signal (chapters
# [03](03_view_synthesis.py) and [04](04_photometric_losses.py)). Metric scale comes from the vehicle's
# speed times the time between frames.
#
# ## What SynDistNet adds
#
# The paper's contributions, each a chapter of this course:
#
# 1. a **general, adaptive robust loss** (Barron, CVPR 2019) in place of L1 for the photometric error
#    ([chapter 04](04_photometric_losses.py));
# 2. a ResNet encoder with **local self-attention** layers ([chapter 05](05_self_attention_encoder.py));
# 3. **semantic guidance** of the distance decoder through **pixel-adaptive convolutions**
#    ([chapter 06](06_semantic_guidance.py));
# 4. **masking of moving objects** out of the photometric loss using segmentation warped between frames
#    (chapter 07);
# 5. one-stage multi-task training balanced by **homoscedastic uncertainty** (chapter 08).
#
# The figure below is drawn with matplotlib by a cell whose code the book hides (`#| echo: false`).

# %%
#| echo: false
import matplotlib.pyplot as plt
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch


def box(ax, xy, w, h, text, color):
    ax.add_patch(FancyBboxPatch(xy, w, h, boxstyle="round,pad=0.02", fc=color, ec="0.25", lw=1.2))
    ax.text(xy[0] + w / 2, xy[1] + h / 2, text, ha="center", va="center", fontsize=9, wrap=True)


def arrow(ax, start, end, text="", style="-|>"):
    ax.add_patch(FancyArrowPatch(start, end, arrowstyle=style, mutation_scale=12, lw=1.2, color="0.2"))
    if text:
        ax.text((start[0] + end[0]) / 2, (start[1] + end[1]) / 2 + 0.12, text, ha="center", fontsize=8)


fig, ax = plt.subplots(figsize=(11, 4.6))
ax.set_xlim(0, 11)
ax.set_ylim(0, 4.6)
ax.axis("off")
box(ax, (0.1, 1.9), 1.3, 0.9, "fisheye\nframe $I_t$", "#f2f2f2")
box(ax, (1.9, 1.6), 1.9, 1.5, "ResNet encoder\n+ local\nself-attention\n(ch. 05)", "#cfe2f3")
box(ax, (4.4, 3.0), 2.0, 1.0, "semantic decoder\n(ch. 06)", "#d9ead3")
box(ax, (4.4, 0.6), 2.0, 1.2, "distance decoder\nPAC layers\n(ch. 06)", "#fce5cd")
box(ax, (7.0, 3.0), 1.6, 1.0, "segmentation\nlogits", "#d9ead3")
box(ax, (7.0, 0.6), 1.6, 1.2, "distance $D_t$\n(metres)", "#fce5cd")
box(ax, (9.2, 0.6), 1.7, 1.2, "view synthesis\nfrom $I_{t-1}$\n(ch. 03, 04)", "#ead1dc")
box(ax, (9.2, 3.0), 1.7, 1.0, "cross-entropy\n(labels)", "#d9ead3")
box(ax, (9.2, 1.95), 1.7, 0.7, "dynamic mask μ\n(ch. 07)", "#fff2cc")
arrow(ax, (1.4, 2.35), (1.9, 2.35))
arrow(ax, (3.8, 2.7), (4.4, 3.4), "features")
arrow(ax, (3.8, 2.0), (4.4, 1.2))
arrow(ax, (5.4, 3.0), (5.4, 1.8), "guidance")
arrow(ax, (6.4, 3.5), (7.0, 3.5))
arrow(ax, (6.4, 1.2), (7.0, 1.2))
arrow(ax, (8.6, 1.2), (9.2, 1.2))
arrow(ax, (8.6, 3.5), (9.2, 3.5))
arrow(ax, (8.6, 3.2), (9.5, 2.65))
arrow(ax, (10.05, 1.95), (10.05, 1.8))
ax.text(5.5, 0.15, "losses weighted by learned homoscedastic uncertainty (ch. 08); trained with Ranger (ch. 09)",
        ha="center", fontsize=9, style="italic")
ax.set_title("SynDistNet in one picture: one encoder, two decoders, the distance decoder guided by semantics")
plt.show()

# %% [markdown]
# ## The map of the course
#
# The **main chapters** tell the paper's story, one step each: what the step is for, the paper's equation,
# the obvious implementation and the good one, a check, figures, an exercise. The **appendices** hold the
# machinery behind a step (how the synthetic world is rendered, the dataset formats, the hand-written
# backward passes, the numerics of the robust loss); a main chapter links to its appendix where it uses
# the results, and you can skip the appendices on a first reading. Both export into the package. A row
# marked *to come* is a chapter not yet in this edition.

# %%
#| echo: false
from IPython.display import Markdown, display

from syndist.literate import chapter_files, find_root

# (file prefix, chapter, what it teaches, what it exports into the package)
COURSE = [
    ("00", "00 · introduction", "the problem, this map, how to run the course", "`syndist.grading`"),
    ("01", "01 · fisheye geometry", "WoodScape's radial-polynomial lens, projection, unprojection, pinhole, crop and resize",
     "`syndist.lens`, `syndist.camera`"),
    ("02", "02 · a synthetic fisheye world", "frame pairs with exact distance, semantics and poses; where moving objects break the method",
     "`syndist.scenes`, `syndist.woodscape`, `syndist.world.rig`"),
    ("03", "03 · view synthesis", "SE(3), back-projection along rays, reprojection, sampling", "`syndist.geometry`"),
    ("04", "04 · photometric losses", "SSIM, Barron's adaptive robust loss, minimum reprojection, auto-masking, smoothness, scale",
     "`syndist.losses`"),
    ("05", "05 · self-attention encoder", "ResNet-18/50, local self-attention, the pose network",
     "`syndist.models.resnet`, `.attention`, `.pose`"),
    ("06", "06 · semantic guidance", "pixel-adaptive convolution, the decoders, SynDistNet assembled",
     "`syndist.models.pac`, `.decoders`, `.syndistnet`"),
    ("07", "07 · dynamic objects", "warping labels, the dynamic mask μ, moving-object detection", "`syndist.masking`"),
    ("08", "08 · multi-task weighting", "the semantic loss, homoscedastic uncertainty", "`syndist.mtl`"),
    ("09", "09 · training", "Ranger, the training step, metrics, checkpoints, the commands, several GPUs",
     "`syndist.optim`, `.metrics`, `.objective`, `.train`"),
    ("10", "10 · the ablations", "the paper's ablations re-run on the synthetic benchmark, decided against "
     "seed noise", "`syndist.ablation`"),
    ("11", "11 · your own camera", "an OpenCV calibration, a recording imported, ONNX export, point clouds",
     "`syndist.camera_opencv`, `syndist.recording`, `syndist.deploy`"),
    ("a", "A · building the synthetic world", "ray casting, textures, agents, supersampling",
     "`syndist.world`: `.city`, `.textures`, `.raycast`, `.renderer`"),
    ("b", "B · dataset formats on disk", "WoodScape and KITTI layouts, writers and readers", "`syndist.writers`, `syndist.data`"),
    ("c", "C · a fast camera", "the backward pass by hand, inverse tables, batching",
     "`syndist.lens`, `syndist.camera`, `syndist.validation`"),
    ("d", "D · computing log Z(α)", "the adaptive loss's partition function and its numerics", "`syndist.robust_loss`"),
    ("e", "E · fast layers", "self-attention and pixel-adaptive convolution at training speed",
     "`syndist.models.attention`, `.pac`"),
    ("f", "F · the training machinery", "configuration files, processes and threads, checkpoints that resume exactly, "
     "the loop, evaluation and prediction",
     "`syndist.config`, `.pipeline`, `.checkpoint`, `.evaluation`, `.predict`, `.train`, `.moved`"),
    ("g", "G · the objective's machinery", "the loss's configuration, containers and validation; several scales; "
     "the velocity alternative", "`syndist.losses`"),
    ("h", "H · the ResNet in detail", "the classifier with torchvision's names, ImageNet weights loaded strictly, "
     "the k-frame stem", "`syndist.models.resnet`"),
    ("i", "I · your own data: file formats and export plumbing", "OpenCV calibration files, the recording "
     "import's validation, the ONNX export's plumbing",
     "`syndist.camera_opencv`, `syndist.recording`, `syndist.onnx_export`, `syndist.predict`, `syndist.deploy`"),
    ("j", "J · the ablation's machinery", "tables from finished runs, the runner behind `syndist ablate`, the "
     "panels, a miniature ablation interrupted and resumed",
     "`syndist.ablation`, `syndist.models.syndistnet`"),
]
written = {path.stem.split("_")[0] for path in chapter_files(find_root())}
rows = ["| chapter | teaches | exports |", "| --- | --- | --- |"]
for prefix, title, teaches, exports in COURSE:
    if prefix == "a":
        rows.append("| **appendices** | | |")
    rows.append(f"| {title} | {teaches if prefix in written else '*to come*: ' + teaches} | {exports} |")
display(Markdown("\n".join(rows)))

# %%
#| hide
from syndist.grading import check

check(written <= {prefix for prefix, *_ in COURSE}, "every chapter and appendix of the book is on the map")

# %% [markdown]
# ## How to run the course
#
# ```bash
# make test   # set-up on first use, then every check: export, lint, tests, every chapter and exercise
# make book   # this book, rendered to _build/html
# make lab    # JupyterLab; book/*.py and exercises/*.py open as notebooks (jupytext)
# ```
#
# Each chapter is a py:percent file in `book/`. In JupyterLab, right-click it and choose *Open With →
# Notebook*; each runs in about a minute on a laptop CPU. Cells that start with `#| export` are the
# package: `syndist export` copies them into `syndist/`, and `syndist export --check` fails whenever the
# chapters and the package disagree. If you change an exported cell, run `syndist export` and your own
# `import syndist` sees the change.
#
# Each chapter has an exercise in `exercises/NN_topic.py`. Fill in the cells marked `raise
# NotImplementedError`, then run the last cell: it tells you whether your answer is right, and how far off
# it is. Solutions are in `exercises/solutions/`.
#
# The repository's `CONTRIBUTING.md` sets out the conventions every chapter follows (tensor shapes and
# units, pixel centres, camera and vehicle frames, the direction of a pose), how chapters export into the
# package, and how to add a chapter, an appendix or an exercise.
#
# ## Notation
#
# | symbol | meaning | in code |
# | --- | --- | --- |
# | $I_t$, $I_{t'}$ | the target frame and a source frame (previous or next), RGB in [0, 1] | `image`, `image_prev` |
# | $p = (u, v)$ | a pixel; the centre of the top-left pixel is (0, 0) | `pixels`, `B×2×N` |
# | $\mathbf{X} = (x, y, z)$ | a point in the camera frame: x right, y down, z forward (OpenCV) | `points`, `B×3×N` |
# | $\theta$, $\rho(\theta)$ | angle of incidence; its image radius in pixels | `theta`, `rho` |
# | $D_t$ | distance map (metres along the ray) | `distance`, `B×1×H×W` |
# | $T_{t\to t'}$ | 4×4 pose taking points in camera $t$'s frame into camera $t'$'s | `T`, `B×4×4` |
# | $\hat I_{t'\to t}$ | $I_{t'}$ warped into frame $t$ | `reconstructed` |
# | $\rho(x, \alpha, c)$ | Barron's general robust loss (same letter as the lens, as in the papers) | `general_loss` |
#
# Semantic classes are WoodScape's ten: 0 void, 1 road, 2 lanemarks, 3 curb, 4 person, 5 rider, 6 vehicles,
# 7 bicycle, 8 motorcycle, 9 traffic sign; classes 4 to 8 can move.

# %% [markdown]
# ## How the exercises grade themselves
#
# The exercises compare your result with a reference and print what Karpathy's `cmp` prints in his
# micrograd lectures: whether the two are **exact**, **close** (within a tolerance) or **wrong**, and the
# largest difference. This small module is the first thing the course exports.

# %%
#| default_exp grading
#| export
"""Self-grading for the exercises: compare a learner's answer with a reference and say so plainly."""

import contextlib
import inspect
import math
import pkgutil
import types

import numpy as np
import torch


def _as_array(value) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().double().numpy()
    return np.asarray(value, dtype=np.float64)


# %%
#| export
def compare(name: str, got, expected, atol: float = 1e-6, rtol: float = 1e-5) -> bool:
    """Print whether ``got`` equals ``expected``: exact, close (``|got − expected| ≤ atol + rtol·|expected|``)
    or wrong, with the largest absolute difference; raise ``AssertionError`` when wrong.

    Args:
        name: what is compared, printed in the verdict.
        got: the learner's value (tensor, array or number).
        expected: the reference value, of the same shape.
        atol: absolute tolerance.
        rtol: relative tolerance.

    Returns:
        ``True`` when exact or close.

    Raises:
        AssertionError: the shapes differ, or a value is outside the tolerance (or NaN where the reference
            is not).
    """
    a, b = _as_array(got), _as_array(expected)
    if a.shape != b.shape:
        raise AssertionError(f"✗ {name}: wrong shape, expected {b.shape}, got {a.shape}")
    exact = bool(np.array_equal(a, b, equal_nan=True))
    close = bool(np.allclose(a, b, atol=atol, rtol=rtol, equal_nan=True))
    diff = np.abs(a - b)
    max_diff = float(np.nanmax(diff)) if diff.size and not np.all(np.isnan(diff)) else 0.0
    if math.isnan(max_diff) or np.any(np.isnan(a) != np.isnan(b)):
        raise AssertionError(f"✗ {name}: NaN where the reference has a number (or the other way round)")
    verdict = "exact" if exact else "close" if close else "WRONG"
    print(f"{'✓' if close else '✗'} {name:<32s} {verdict:<6s} max |diff| = {max_diff:.3g}")
    if not close:
        raise AssertionError(f"✗ {name}: max |diff| = {max_diff:.3g} exceeds atol={atol:g}, rtol={rtol:g}")
    return True


# %%
#| export
def check(condition: bool, message: str) -> None:
    """Print ``✓ message`` when ``condition`` holds; raise ``AssertionError("✗ message")`` when it does not."""
    if not bool(condition):
        raise AssertionError(f"✗ {message}")
    print(f"✓ {message}")


# %% [markdown]
# Some exercises ask you to write by hand what the package already has: a layer's forward pass, a mask, a
# metric. Calling the package's function would pass the comparison and teach nothing, so their checks call
# your functions inside `forbid(...)`. While the block runs, each package function it names is replaced by a
# stand-in that fails with "this exercise asks you to write it yourself" and names the function; when the
# block ends, however it ends, the functions are themselves again. The function object itself is changed,
# not a name that points to it, so the refusal holds however your code reaches it: through its module, by a
# name imported earlier, or, for a layer's `forward`, by calling the layer.

# %%
#| export
REFUSAL = "✗ your answer calls {name}: this exercise asks you to write it yourself"
"""The message of a call refused by :class:`forbid` (``{name}``: the function's dotted name)."""


def _resolve(target) -> tuple[str, types.FunctionType]:
    """The dotted name and the plain Python function behind ``target`` (a dotted name or a function)."""
    if isinstance(target, str):
        name, found = target, pkgutil.resolve_name(target)
    else:
        found = target
        name = f"{getattr(found, '__module__', '?')}.{getattr(found, '__qualname__', repr(found))}"
    found = getattr(found, "__func__", found)  # a classmethod's function
    if hasattr(found, "cache_info"):
        raise TypeError(f"forbid: {name} is cached (functools.lru_cache): a cached call would not reach it")
    function = inspect.unwrap(found)  # through decorators made with functools.wraps
    if not isinstance(function, types.FunctionType) or function.__code__.co_freevars:
        raise TypeError(f"forbid: {name} is not a plain Python function (a builtin, a class or a closure "
                        "cannot be refused)")
    return name, function


def _refusal(function: types.FunctionType, name: str) -> types.CodeType:
    """The code of a function named like ``function`` whose one statement raises the refusal of ``name``.

    The message is a constant of that code: the refusal runs with ``function``'s globals, so it can look up
    no name of this module.
    """
    source = f"def refused(*args, **kwargs):\n    raise AssertionError({REFUSAL.format(name=name)!r})\n"
    namespace = {}
    exec(compile(source, f"<forbid {name}>", "exec"), namespace)
    return namespace["refused"].__code__.replace(co_name=function.__code__.co_name)


class forbid(contextlib.ContextDecorator):
    """While a block runs, the functions named refuse to be called: ``with forbid("syndist.masking.dynamic_mask"):``.

    Inside the block each function raises ``AssertionError`` with :data:`REFUSAL` ("✗ your answer calls
    syndist.masking.dynamic_mask: this exercise asks you to write it yourself"); when the block ends, by its
    last line or by an exception, each is restored. The function's code is swapped, not a name bound to it,
    so the refusal holds however it is reached: through its module, by a name imported before the block,
    from inside another package function, or, for a method such as a layer's ``forward``, through the
    layer's call. One ``forbid`` may guard several blocks, nested or one after the other, and works as a
    decorator too.

    Args:
        *functions: dotted names (``"syndist.models.attention.LocalSelfAttention.forward"``) or the
            functions themselves: plain Python functions or methods (a decorator made with
            ``functools.wraps``, such as ``torch.no_grad()``, is looked through), not builtins, classes or
            closures.

    Raises:
        AttributeError, ModuleNotFoundError: a name that does not exist, when the ``forbid`` is made.
        TypeError: something that is not a plain Python function, or a cached one, when the ``forbid`` is
            made.
    """

    def __init__(self, *functions) -> None:
        self.names: dict[types.FunctionType, str] = {}
        for target in functions:
            name, function = _resolve(target)
            self.names.setdefault(function, name)
        self._refusals = {function: _refusal(function, name) for function, name in self.names.items()}
        self._saved: list[dict[types.FunctionType, types.CodeType]] = []

    def __enter__(self) -> "forbid":
        self._saved.append({function: function.__code__ for function in self.names})
        for function, refusal in self._refusals.items():
            function.__code__ = refusal
        return self

    def __exit__(self, *exception) -> bool:
        for function, code in self._saved.pop().items():
            function.__code__ = code
        return False

    def __repr__(self) -> str:
        return f"forbid({', '.join(self.names.values())})"


# %% [markdown]
# A check cell in an exercise looks like this, and so does a check cell in a chapter: it asserts something
# real, and fails loudly when it does not hold.

# %%
compare("π from atan", 4 * math.atan(1.0), math.pi)
compare("a float32 sum", torch.tensor([0.1, 0.2]).sum(), 0.3, atol=1e-6)
try:
    compare("a wrong answer", torch.tensor([1.0, 2.0]), torch.tensor([1.0, 2.5]))
except AssertionError as error:
    print("caught:", error)
else:
    raise RuntimeError("compare accepted a wrong answer")

# %% [markdown]
# And this is how a check refuses a shortcut: an answer that inverts a pose by calling the package's
# `invert_pose` fails inside the block, and `invert_pose` works again after it.

# %%
from syndist.geometry import invert_pose


def my_inverse(T: torch.Tensor) -> torch.Tensor:
    """A learner's answer that calls the package instead of inverting [R t] by hand."""
    return invert_pose(T)


pose = torch.eye(4)[None]
pose[0, :3, 3] = torch.tensor([1.0, 2.0, 3.0])
with forbid("syndist.geometry.invert_pose"):
    try:
        my_inverse(pose)
    except AssertionError as error:
        print("caught:", error)
    else:
        raise RuntimeError("forbid let the package's function through")
compare("invert_pose after the block", my_inverse(pose)[0, :3, 3], [-1.0, -2.0, -3.0], atol=0, rtol=0)

# %% [markdown]
# ## Summary
#
# - Fisheye networks predict **distance** along the ray, not depth, because depth is meaningless beyond 90°.
# - They learn it **without labels** from video by view synthesis, with metric scale from odometry.
# - SynDistNet adds a robust adaptive loss, self-attention, semantic guidance by pixel-adaptive convolutions,
#   dynamic-object masking and uncertainty-weighted multi-task training.
# - The book and the package are one: `#| export` cells become `syndist`.
#
# ## References
#
# - V. Ravi Kumar, M. Klingner, S. Yogamani, S. Milz, T. Fingscheidt, P. Mäder. *SynDistNet: Self-Supervised
#   Monocular Fisheye Camera Distance Estimation Synergized with Semantic Segmentation for Autonomous
#   Driving.* WACV 2021.
# - S. Yogamani et al. *WoodScape: A multi-task, multi-camera fisheye dataset for autonomous driving.* ICCV 2019.
# - C. Godard, O. Mac Aodha, M. Firman, G. Brostow. *Digging into Self-Supervised Monocular Depth
#   Estimation* (monodepth2). ICCV 2019.
# - J. T. Barron. *A General and Adaptive Robust Loss Function.* CVPR 2019.
#
# ## Exercise
#
# `exercises/00_introduction.py`: convert a fisheye pixel's distance into pinhole depth, and see for
# yourself where depth stops making sense.
