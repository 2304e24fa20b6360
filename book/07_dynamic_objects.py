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
# # 07 · Dynamic objects: warped segmentation, the mask μ, and moving-object detection

# %%
#| default_exp masking
#| export
"""Dynamic objects in the photometric loss (chapter 07): segmentation warped between frames, SynDistNet's
dynamic-object mask ``μ`` (Eq. 8), and the detection of *moving* dynamic objects by the IoU of warped and
target segmentation (Klingner et al., ECCV 2020), applied to the fraction ``ε`` of images that move most.

Conventions (the repository's ``CONTRIBUTING.md``): labels are ``B×H×W`` int64 WoodScape classes 0–9;
masks are ``B×1×H×W`` bool, true where a pixel is *kept* in the loss; poses ``T_t→s`` are ``B×4×4``.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from syndist.geometry import view_synthesis
from syndist.validation import check_shape, check_tensor

NUM_CLASSES = 10
"""WoodScape's classes: 0 void, 1 road, 2 lanemarks, 3 curb, 4 person, 5 rider, 6 vehicles, 7 bicycle,
8 motorcycle, 9 traffic_sign."""

DYNAMIC_CLASSES: tuple[int, ...] = (4, 5, 6, 7, 8)
"""The set ``S_DC`` of potentially dynamic classes of the paper's Eq. 8: person, rider, vehicles, bicycle,
motorcycle (the classes of WoodScape that can move; the same ids as ``syndist.scenes.DYNAMIC_CLASSES``)."""


def check_labels(name: str, labels, sizes: dict[str, int] | None = None) -> dict[str, int]:
    """Require ``B×H×W`` integer labels with ids in ``0 … NUM_CLASSES − 1``; returns the sizes bound.

    The range check reads two numbers back from the device (``min`` and ``max``): one synchronisation.

    Raises:
        ValueError: ``"labels: expected an integer tensor of class ids, got torch.float32"``, or
            ``"labels: expected class ids in 0…9, got 12"``, or a shape message from ``check_shape``.
    """
    check_tensor(name, labels)
    if labels.dtype == torch.bool or labels.is_floating_point() or labels.is_complex():
        raise ValueError(f"{name}: expected an integer tensor of class ids, got {labels.dtype}")
    bound = check_shape(name, labels, "B×H×W", sizes)
    if labels.numel():
        low, high = int(labels.min()), int(labels.max())
        if low < 0 or high >= NUM_CLASSES:
            bad = low if low < 0 else high
            raise ValueError(f"{name}: expected class ids in 0…{NUM_CLASSES - 1}, got {bad}")
    return bound


def _class_table(classes, device) -> torch.Tensor:
    """A ``NUM_CLASSES`` bool lookup table, true at the ids in ``classes`` (validated)."""
    if isinstance(classes, (str, bytes)) or not isinstance(classes, Sequence):
        raise ValueError(f"classes: expected a sequence of class ids, got {type(classes).__name__}")
    table = torch.zeros(NUM_CLASSES, dtype=torch.bool, device=device)
    for c in classes:
        if isinstance(c, bool) or not isinstance(c, numbers.Integral) or not 0 <= c < NUM_CLASSES:
            raise ValueError(f"classes: expected class ids in 0…{NUM_CLASSES - 1}, got {c!r}")
        table[int(c)] = True
    return table


# %%
#| export
def warp_labels(labels: torch.Tensor, range_map: torch.Tensor, T: torch.Tensor,
                camera) -> tuple[torch.Tensor, torch.Tensor]:
    """A source frame's segmentation seen from the target: ``M_{s→t}(p) = M_s⟨π(T_t→s · D_t(p) · r(p))⟩``.

    The very projection that warps the images (``syndist.geometry.view_synthesis``), with **nearest**
    sampling instead of bilinear (paper, Sec. 3.4: a blend of class ids 4 and 8 is not class 6). The labels go
    through ``grid_sample`` as float32, which holds the ids 0–9 exactly. No gradient: the mask is a constant
    of the loss, so ``range_map`` may require grad and is used detached.

    Args:
        labels: ``B×H×W`` int64 labels ``M_s`` of the source frame (ids 0–9).
        range_map: ``B×1×H×W`` range ``D_t`` of the *target* frame (metres; distance for fisheye, depth for
            pinhole), predicted or true.
        T: ``B×4×4`` pose ``T_t→s`` (target camera frame into source camera frame).
        camera: the camera of both frames, batch ``B`` or 1, size ``W×H``.

    Returns:
        ``warped``: ``B×H×W`` int64 ``M_{s→t}``; where not ``valid`` it holds a border label, to be ignored.
        ``valid``: ``B×1×H×W`` bool, as ``view_synthesis`` returns it.

    Example:
        With the identity pose every pixel lands on itself: ``warp_labels(M, D, torch.eye(4)[None], camera)``
        returns ``M`` unchanged for any ``D`` (and ``valid`` true inside the lens's field of view).
    """
    sizes = check_labels("labels", labels, {"H": camera.height, "W": camera.width})
    check_shape("range_map", range_map, "B×1×H×W", sizes)
    with torch.no_grad():
        warped, valid = view_synthesis(labels.unsqueeze(1).float(), range_map.detach().float(), T.detach().float(),
                                       camera, mode="nearest")
    return warped.squeeze(1).round().long(), valid  # round(): exact already, but never truncate 5.9999 to 5


# %%
#| export
def _as_sequence(name: str, value) -> list:
    """One tensor or a sequence of tensors, as a list (``None`` stays ``None``)."""
    if value is None:
        return None
    if isinstance(value, torch.Tensor):
        return [value]
    if isinstance(value, Sequence) and not isinstance(value, (str, bytes)) and len(value) > 0:
        return list(value)
    raise ValueError(f"{name}: expected a tensor or a non-empty sequence of tensors, got {type(value).__name__}")


def _sources(target_labels, warped_labels, valid) -> tuple[list[torch.Tensor], list[torch.Tensor] | None]:
    """Validate the arguments shared by ``dynamic_mask`` and ``moving_iou``."""
    sizes = check_labels("target_labels", target_labels)
    warped = _as_sequence("warped_labels", warped_labels)
    for i, labels in enumerate(warped):
        check_labels(f"warped_labels[{i}]", labels, sizes)
    masks = _as_sequence("valid", valid)
    if masks is not None:
        if len(masks) != len(warped):
            raise ValueError(f"valid: expected {len(warped)} masks, one per warped source, got {len(masks)}")
        for i, mask in enumerate(masks):
            check_shape(f"valid[{i}]", mask, "B×1×H×W", sizes)
            if mask.dtype != torch.bool:
                raise ValueError(f"valid[{i}]: expected a bool tensor, got {mask.dtype}")
    return warped, masks


def dynamic_mask(target_labels: torch.Tensor, warped_labels, valid=None,
                 classes: Sequence[int] = DYNAMIC_CLASSES) -> torch.Tensor:
    """SynDistNet's dynamic-object mask ``μ_t`` (paper, Eq. 8): 1 where the pixel is dynamic in no frame.

    ``μ_t,ij = 1`` if ``M_t,ij ∉ S_DC`` and ``M_{t'→t},ij ∉ S_DC`` for every warped source ``t'``, else 0.
    A warped label where its warp is not ``valid`` (outside the source image or the lens's field of view) is
    a border copy, not an observation: it does not make a pixel dynamic (the photometric loss ignores that
    source there anyway).

    One table lookup per frame (``table[labels]``), whatever the number of classes.

    Args:
        target_labels: ``B×H×W`` int64 ``M_t`` (predicted or true; ids 0–9).
        warped_labels: ``B×H×W`` int64 ``M_{t'→t}`` (``warp_labels``), or a sequence of them (``t−1``, ``t+1``).
        valid: ``None`` (all valid), or one ``B×1×H×W`` bool mask per warped source (``warp_labels``'s).
        classes: the dynamic classes ``S_DC``.

    Returns:
        ``μ``: ``B×1×H×W`` bool, true where the pixel is kept in the loss.

    Example:
        A car (6) in the target where the warped source shows road (1), and a pedestrian (4) warped onto the
        road of the target: both pixels get ``μ = 0``; road in both gets ``μ = 1``.
    """
    warped, masks = _sources(target_labels, warped_labels, valid)
    table = _class_table(classes, target_labels.device)
    dynamic = table[target_labels]  # B×H×W
    for i, labels in enumerate(warped):
        seen = table[labels]
        dynamic = dynamic | (seen if masks is None else seen & masks[i][:, 0])
    return ~dynamic.unsqueeze(1)  # B×1×H×W


def moving_iou(target_labels: torch.Tensor, warped_labels, valid=None,
               classes: Sequence[int] = DYNAMIC_CLASSES) -> torch.Tensor:
    """Per image, the IoU of the dynamic-class pixels of the target and of the warped sources.

    ``IoU = Σ_t' |A ∩ B_t'| / Σ_t' |A ∪ B_t'|`` with ``A`` the dynamic pixels of ``M_t`` and ``B_t'`` those of
    ``M_{t'→t}``, counted where the warp of ``t'`` is valid. The counts are summed over the sources before
    the division (Klingner et al.'s implementation accumulates one confusion matrix over the warped frames).
    The warp assumes a static world, so a dynamic object that stands still lands on itself (IoU near 1) and a
    moving one lands beside itself (low IoU).

    Args:
        target_labels, warped_labels, valid, classes: as for ``dynamic_mask``.

    Returns:
        ``(B,)`` float32 IoU in [0, 1], NaN for an image where no frame has a dynamic pixel.

    Example:
        A 10-pixel car in the target and the same car shifted by 5 pixels in the warped source:
        ``|A ∩ B| = 5``, ``|A ∪ B| = 15``, IoU = 1/3.
    """
    warped, masks = _sources(target_labels, warped_labels, valid)
    table = _class_table(classes, target_labels.device)
    target = table[target_labels]  # B×H×W
    intersection = torch.zeros(target.shape[0], dtype=torch.float32, device=target.device)
    union = torch.zeros_like(intersection)
    for i, labels in enumerate(warped):
        seen = table[labels]
        counted = torch.ones_like(seen) if masks is None else masks[i][:, 0]
        intersection += (target & seen & counted).sum(dim=(1, 2))
        union += ((target | seen) & counted).sum(dim=(1, 2))
    return torch.where(union > 0, intersection / union.clamp_min(1), torch.nan)


# %%
#| export
def segmentation_labels(logits: torch.Tensor) -> torch.Tensor:
    """The predicted segmentation ``M = argmax_s Y_s`` of the semantic head, without gradient (paper, Sec. 3.2).

    Args:
        logits: ``B×S×H×W`` semantic logits (or posteriors).

    Returns:
        ``B×H×W`` int64 labels.
    """
    check_shape("logits", logits, "B×S×H×W")
    return logits.detach().argmax(dim=1)


def moving_object_mask(mu: torch.Tensor, selected: torch.Tensor) -> torch.Tensor:
    """``μ`` where an image was selected as moving, all ones elsewhere: the mask the photometric loss takes.

    Args:
        mu: ``B×1×H×W`` bool, ``dynamic_mask``'s.
        selected: ``(B,)`` bool, ``MovingObjectMasking.select``'s.

    Returns:
        ``B×1×H×W`` bool, for ``PhotometricLoss(..., mask=...)`` (chapter 04).
    """
    sizes = check_shape("mu", mu, "B×1×H×W")
    check_shape("selected", selected, "B", sizes)
    if mu.dtype != torch.bool or selected.dtype != torch.bool:
        raise ValueError(f"mu, selected: expected bool tensors, got {mu.dtype}, {selected.dtype}")
    return mu | ~selected.view(-1, 1, 1, 1)


# %%
#| export
@dataclass(frozen=True)
class MaskingConfig:
    """How training masks dynamic objects; never mutated (chapter 07)."""

    use_masking: bool = field(default=True, metadata={
        "help": "mask moving dynamic objects out of the photometric loss (paper Sec. 3.4; 'Mask' in Table 2)"})
    epsilon: float = field(default=0.1, metadata={
        "help": "ε: fraction of images masked, those of lowest IoU (Klingner et al.'s default 0.1)"})
    start_epoch: int = field(default=12, metadata={
        "help": "first epoch (from 0) that masks; IoUs are logged from the epoch before (ours: 12 of 17)"})
    ground_truth_labels: bool = field(default=False, metadata={
        "help": "warp ground-truth labels instead of the predicted segmentation (ablation; the paper predicts)"})

    def __post_init__(self) -> None:
        _check_epsilon(self.epsilon)
        _check_epoch("start_epoch", self.start_epoch)


def _check_epsilon(epsilon) -> float:
    if isinstance(epsilon, bool) or not isinstance(epsilon, numbers.Real) or not 0 <= epsilon <= 1:
        raise ValueError(f"epsilon: expected a number in [0, 1], got {epsilon!r}")
    return float(epsilon)


def _check_epoch(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 0:
        raise ValueError(f"{name}: expected an integer ≥ 0, got {value!r}")
    return int(value)


# %%
#| export
class MovingObjectMasking:
    """Which images have moving dynamic objects: IoU below the ``ε``-quantile of the previous epoch's IoUs.

    Klingner et al. (ECCV 2020, Sec. 3.3) mask the dynamic objects of the images whose warped segmentation
    agrees least with the target's; SynDistNet applies ``μ`` to "an imposed fraction ε of images, in which the
    objects are detected as mostly moving" (Sec. 3.4). During an epoch ``select`` logs the IoUs it is given
    and compares them with the threshold of the epoch before; ``end_epoch`` turns the log into the next
    threshold, ``np.quantile(log, ε)`` (linear interpolation, as ``np.percentile`` in Klingner et al.'s code).
    An image is masked when its IoU is *below* the threshold; a NaN IoU (no dynamic pixel) is never logged or
    masked.

    Several processes (DistributedDataParallel): each logs its own images; before ``end_epoch`` every process
    calls ``gather()`` (or gathers ``log`` itself and calls ``merge``), so that all compute the same
    threshold from the IoUs of the whole epoch::

        masking.gather()      # all_gather_object of every process's log, then merge: a collective call
        masking.end_epoch()

    Args:
        epsilon: ``ε`` in [0, 1], the fraction of images masked (0.1 as Klingner et al.).
        start_epoch: the first epoch (counted from 0) that masks; the IoUs are needed from the epoch before,
            ``start_epoch − 1`` (see ``collecting``). The papers say neither; Klingner et al.'s code starts
            at epoch 15 of 20, the course at 12 of SynDistNet's 17, when its learning rate drops.

    Example:
        >>> masking = MovingObjectMasking(epsilon=0.5, start_epoch=1)
        >>> masking.select(torch.tensor([0.2, 0.9, float("nan"), 0.6])).tolist()  # epoch 0: logs, masks none
        [False, False, False, False]
        >>> masking.end_epoch()  # the median of 0.2, 0.9, 0.6
        0.6
        >>> masking.select(torch.tensor([0.5, 0.7])).tolist()
        [True, False]
    """

    def __init__(self, epsilon: float = 0.1, start_epoch: int = 12) -> None:
        self.epsilon = _check_epsilon(epsilon)
        self.start_epoch = _check_epoch("start_epoch", start_epoch)
        self.epoch = 0
        self.threshold: float | None = None  # from the previous epoch's log; None: mask nothing
        self._log: list[torch.Tensor] = []  # the running epoch's IoUs, on their device (no sync per step)

    @property
    def collecting(self) -> bool:
        """Whether this epoch's IoUs matter (from ``start_epoch − 1`` on): before, a trainer may skip them."""
        return self.epoch >= self.start_epoch - 1

    @property
    def active(self) -> bool:
        """Whether ``select`` can return true this epoch."""
        return self.epoch >= self.start_epoch and self.threshold is not None

    @property
    def log(self) -> list[float]:
        """The running epoch's finite IoUs, in the order logged (a copy; reading it synchronises)."""
        if not self._log:
            return []
        values = torch.cat([v.cpu() for v in self._log]).double()
        return values[torch.isfinite(values)].tolist()

    def select(self, ious: torch.Tensor) -> torch.Tensor:
        """Log a batch's IoUs and say which of its images to mask.

        Args:
            ious: ``(B,)`` float, ``moving_iou``'s (NaN where an image has no dynamic pixel).

        Returns:
            ``(B,)`` bool on the device of ``ious``: ``IoU < threshold`` from ``start_epoch`` on, else false.
        """
        check_shape("ious", ious, "B")
        if not ious.is_floating_point():
            raise ValueError(f"ious: expected a floating-point tensor, got {ious.dtype}")
        ious = ious.detach()
        self._log.append(ious.flatten())
        if not self.active:
            return torch.zeros_like(ious, dtype=torch.bool)
        return ious < self.threshold  # NaN < x is false: an image without dynamic pixels is never masked

    def merge(self, logs: Sequence[Sequence[float]]) -> None:
        """Replace the running epoch's log by the concatenation of ``logs``: the logs of every process, this
        one's included, as ``torch.distributed.all_gather_object(logs, masking.log)`` returns them.

        The quantile does not depend on the order, so the processes agree on the threshold.
        """
        if isinstance(logs, (str, bytes)) or not isinstance(logs, Sequence):
            raise ValueError(f"logs: expected a sequence of IoU lists (one per process), got {type(logs).__name__}")
        merged = [torch.as_tensor(list(log), dtype=torch.float64).flatten() for log in logs]
        self._log = [torch.cat(merged)] if merged else []

    def gather(self, group=None) -> None:
        """``merge`` the logs of every process of ``group`` (``torch.distributed``); nothing to do in a single
        process. A collective call: every process must make it, at the same point."""
        if not (torch.distributed.is_available() and torch.distributed.is_initialized()):
            return
        world = torch.distributed.get_world_size(group)
        if world == 1:
            return
        logs: list = [None] * world
        torch.distributed.all_gather_object(logs, self.log, group=group)
        self.merge(logs)

    def end_epoch(self) -> float | None:
        """Close the epoch: the threshold for the next one from this one's log (``None`` if it logged no
        finite IoU: the next epoch masks nothing); the log is cleared and ``epoch`` advances.

        Returns:
            The new threshold.
        """
        values = self.log
        self.threshold = float(np.quantile(values, self.epsilon)) if values else None
        self._log = []
        self.epoch += 1
        return self.threshold

    def state_dict(self) -> dict:
        """Plain numbers and a tensor, for a training checkpoint (``torch.load(weights_only=True)`` reads it)."""
        return {"epsilon": self.epsilon, "start_epoch": self.start_epoch, "epoch": self.epoch,
                "threshold": self.threshold, "log": torch.tensor(self.log, dtype=torch.float64)}

    def load_state_dict(self, state: dict) -> None:
        """Restore ``state_dict()``; ``epsilon`` and ``start_epoch`` must be this object's own."""
        for key in ("epsilon", "start_epoch"):
            if key in state and state[key] != getattr(self, key):
                raise ValueError(f"state['{key}']: expected {getattr(self, key)} (this object's), got {state[key]}")
        self.epoch = _check_epoch("state['epoch']", state["epoch"])
        threshold = state["threshold"]
        self.threshold = None if threshold is None else float(threshold)
        log = torch.as_tensor(state["log"], dtype=torch.float64).flatten()
        self._log = [log] if log.numel() else []

    def __repr__(self) -> str:
        return (f"MovingObjectMasking(epsilon={self.epsilon}, start_epoch={self.start_epoch}, epoch={self.epoch}, "
                f"threshold={self.threshold})")


# %%
#| hide
import dataclasses
import math

from syndist.scenes import (
    CAR_COLOURS,
    FRAME_INTERVAL,
    Agents,
    FramePair,
    PrimitiveBuilder,
    Primitives,
    View,
    World,
    _add_car,
    relative_pose,
    render,
)


# %%
#| export scenes
def with_lead_vehicle(world: World, time: float, ahead: float = 12.0, speed_ratio: float = 1.0,
                      clearance: float = 6.0, seed: int = 0) -> World:
    """The world with one more car in the ego lane, ``ahead`` metres in front of the ego vehicle at ``time``,
    driving straight along the ego's heading at ``speed_ratio`` × the ego speed (chapter 07).

    At ``speed_ratio = 1`` on a straight stretch the car keeps its place in the image while the street
    streams past: the case the photometric loss explains best by an infinite distance. Agents that would
    come within ``clearance`` metres of it within a second of ``time`` are removed.

    Args:
        world: a world from ``World.generate``.
        time: seconds into the drive; the car is ``ahead`` metres (rear axle to its centre) in front then.
        ahead: metres, at least 6 (the ego car is 4.9 m long, its rear axle 1 m from its tail).
        speed_ratio: the car's speed over the ego's at ``time`` (1: same speed; 0: a car parked in the lane).
        clearance: metres between the centres of the car and any agent that is kept.
        seed: seeds the car's colour, size and texture.

    Returns:
        A new ``World`` (the same streets and route); the car's pixels are ``moving`` unless
        ``speed_ratio = 0``.
    """
    if not ahead >= 6.0:
        raise ValueError(f"ahead: expected ≥ 6 metres, got {ahead}")
    if not speed_ratio >= 0:
        raise ValueError(f"speed_ratio: expected ≥ 0, got {speed_ratio}")
    rng = np.random.default_rng([world.seed, seed, 7])
    x, y, psi = (float(v) for v in world.route.pose(world.arc_length(time)))
    heading = np.array([math.cos(psi), math.sin(psi)])
    speed = float(world.ego_speed(time)) * speed_ratio
    origin = np.array([x, y]) + heading * (ahead - speed * time)  # centre at t = 0
    window = np.linspace(time - 1.0, time + 1.0, 41)
    path = origin + heading * speed * window[:, None]  # 41×2
    agents = world.agents
    keep = [a for a in range(len(agents))
            if np.min(np.linalg.norm(agents.origin[a, :2].double().numpy()
                                     + agents.velocity[a, :2].double().numpy() * window[:, None] - path, axis=1))
            > clearance]
    renumber = torch.full((max(len(agents), 1),), -1, dtype=torch.long)
    renumber[keep] = torch.arange(len(keep))
    kept_prims = agents.prims.select(torch.isin(agents.prims.instance, torch.tensor(keep, dtype=torch.long)))
    kept_prims = dataclasses.replace(kept_prims, instance=renumber[kept_prims.instance])
    builder = PrimitiveBuilder()
    _add_car(builder, 0.0, 0.0, 0.0, CAR_COLOURS[rng.integers(len(CAR_COLOURS))], rng.uniform(0.9, 1.05),
             speed > 0, len(keep), rng, local=True)
    index = torch.tensor(keep, dtype=torch.long)
    lead = Agents(
        prims=Primitives.cat([kept_prims, builder.build()]),
        origin=torch.cat([agents.origin[index], torch.tensor([[origin[0], origin[1], 0.0]], dtype=torch.float32)]),
        velocity=torch.cat([agents.velocity[index],
                            torch.tensor([[heading[0] * speed, heading[1] * speed, 0.0]], dtype=torch.float32)]),
        yaw=torch.cat([agents.yaw[index], torch.tensor([psi], dtype=torch.float32)]),
        kind=tuple(agents.kind[a] for a in keep) + ("lead",),
    )
    return dataclasses.replace(world, agents=lead)


def render_pair(world: World, camera, time: float, supersample: int = 2, with_next: bool = True) -> FramePair:
    """Frames t−1, t (and t+1) of ``world``'s drive at ``time`` through ``camera``, as ``sample_pair`` renders
    them, for a world built by hand (e.g. ``with_lead_vehicle``).

    Args:
        world: the world.
        camera: a ``FisheyeCamera`` or ``PinholeCamera`` batch (mounted as in ``sample_pair``).
        time: the instant of frame t (seconds, ≥ 1/30).
        supersample: sub-pixel rays per pixel side for the colour.
        with_next: also render frame t+1.

    Returns:
        A ``FramePair``.
    """
    if not time >= FRAME_INTERVAL:
        raise ValueError(f"time: expected ≥ {FRAME_INTERVAL:.6f} seconds (frame t−1 at ≥ 0), got {time}")
    view = View.of(camera, supersample)
    B = view.camera.batch_size
    now, before = render(world, view, time), render(world, view, time - FRAME_INTERVAL)
    following = {}
    if with_next:
        after = render(world, view, time + FRAME_INTERVAL)
        following = dict(
            image_next=after.image, range_next=after.range_map, semantic_next=after.semantic,
            moving_next=after.moving,
            T_next_from_current=relative_pose(world, view.camera, time, time + FRAME_INTERVAL).to(torch.float32),
            displacement_next=torch.full((B,), float(world.arc_length(time + FRAME_INTERVAL)
                                                     - world.arc_length(time))))
    return FramePair(
        image=now.image, image_prev=before.image, range_map=now.range_map, range_prev=before.range_map,
        semantic=now.semantic, semantic_prev=before.semantic, moving=now.moving, moving_prev=before.moving,
        T_prev_from_current=relative_pose(world, view.camera, time, time - FRAME_INTERVAL).to(torch.float32),
        displacement=torch.full((B,), float(world.arc_length(time) - world.arc_length(time - FRAME_INTERVAL))),
        camera=view.camera, time=time, world=world, **following,
    )
