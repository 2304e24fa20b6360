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
#
# Every loss of chapter 04 rests on one assumption: the world is static, and only the camera moves. A car
# that drives in front of us breaks it. Worst is a car at *our* speed: it keeps its place in the image
# while the street streams past, and the only static world that explains a point that does not move under a
# forward motion is a point infinitely far away. The photometric loss is happiest with a hole in the
# distance map where the car is. SynDistNet (Ravi Kumar et al., WACV 2021, Sec. 3.4, "Dealing With Dynamic
# Objects") removes such objects from the loss with the semantic segmentation the network predicts anyway.
# It warps the segmentation $M_{t'}$ of each source frame into the target "using nearest neighbour instead
# of bilinear sampling", giving $M_{t'\to t}$, and with the set $\mathcal{S}_{\mathrm{DC}}$ of dynamic classes
# defines the mask (Eq. 7)
#
# $$\mu_{t,ij} = \begin{cases} 1, & M_{t,ij} \notin \mathcal{S}_{\mathrm{DC}} \;\land\;
#   M_{t'\to t,ij} \notin \mathcal{S}_{\mathrm{DC}} \\ 0, & \text{else,} \end{cases}$$
#
# applied pixel-wise to the reconstruction loss. Not to every image: "we only want to mask out *moving*
# DC-objects … we intend to learn the depth of dynamic objects from parking cars, but not from driving ones".
# The paper detects moving objects "using the consistency of the target segmentation mask and the projected
# segmentation mask", and applies $\mu_t$ "only to an imposed fraction $\epsilon$ of images, in which the
# objects are detected as mostly moving". The detection is the method of Klingner et al. (ECCV 2020,
# SGDepth), which SynDistNet builds on: per image, the IoU of the dynamic pixels of $M_t$ and of
# $M_{t'\to t}$; the images masked are those whose IoU is below the $\epsilon$-quantile of the IoUs of the
# previous epoch ($\epsilon = 0.1$ by default in that paper's code).
#
# The sections: 1 the failure, measured · 2 warping labels · 3 the mask μ, obvious and vectorised ·
# 4 the failure fixed, and the paper's Fig. 3 · 5 parked or moving: the IoU and the fraction ε ·
# 6 in training: checkpoints and several processes.

# %%
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.patches import Patch

from syndist.geometry import view_synthesis, visible_in_source
from syndist.grading import check, compare
from syndist.losses import LossConfig, PhotometricLoss, smoothness_loss
from syndist.scenes import sample_pair
from syndist.woodscape import woodscape_camera
from syndist.world.renderer import World

torch.manual_seed(0)
torch.set_num_threads(1)  # small tensors: a second thread only waits for the scheduler

# %% [markdown]
# ## 1 · The failure, measured
#
# The synthetic world of chapter 02 places cars, pedestrians and riders that move in straight lines. For
# this chapter it needs one more: a car in our lane, a few metres ahead, at exactly our speed. Two small
# functions (exported to `syndist.scenes`) add it to a world and render frames $t-1$, $t$, $t+1$ of the
# drive.


# %%
#| hide
import dataclasses
import math

from syndist.scenes import FramePair, relative_pose
from syndist.world.city import CAR_COLOURS, Agents, _add_car
from syndist.world.raycast import PrimitiveBuilder, Primitives
from syndist.world.renderer import View, World, render
from syndist.world.rig import FRAME_INTERVAL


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


# %%
camera = woodscape_camera("FV", 160, 120)
TIME = 2.0  # seconds into the drive: a straight stretch
street = World.generate(0, duration=3.0, moving_objects=False, focus_time=TIME)  # parked cars only
pair = render_pair(with_lead_vehicle(street, TIME, ahead=9.0), camera, TIME)
moving = pair.moving.unsqueeze(1)  # B×1×H×W, the renderer's ground truth
overlap = (pair.moving & pair.moving_prev).sum() / (pair.moving | pair.moving_prev).sum()
print(f"the car covers {int(moving.sum())} pixels at {pair.range_map[moving].median():.2f} m; "
      f"the ego drove {pair.displacement.item():.3f} m since t−1, and {overlap:.1%} of the car's pixels stayed")

# %%
#| echo: false
from syndist.woodscape import CLASS_COLOURS  # chapter 02's colours of the classes, uint8 RGB


def as_rgb(image: torch.Tensor) -> np.ndarray:
    return image[0].permute(1, 2, 0).clamp(0, 1).numpy()


def show(ax, picture, title, **style):
    ax.imshow(picture, **style)
    ax.set_title(title, fontsize=9)
    ax.axis("off")


def inverse_distance(range_map: torch.Tensor) -> np.ndarray:
    return (1.0 / range_map.clamp_min(1.0))[0, 0].numpy()


fig, axes = plt.subplots(1, 4, figsize=(13, 2.6))
show(axes[0], as_rgb(pair.image_prev), "frame t−1")
show(axes[1], as_rgb(pair.image), "frame t")
show(axes[2], CLASS_COLOURS[pair.semantic[0].numpy()], "segmentation (vehicles: blue)")
show(axes[3], inverse_distance(torch.where(pair.range_map > 0, pair.range_map, 1e3)),
     "true inverse distance (1/m)", cmap="magma", vmin=0, vmax=0.35)
fig.suptitle("A car at the ego speed, 3 m ahead: the street moves, the car does not", fontsize=10)
plt.tight_layout()
plt.show()

# %% [markdown]
# Why the loss wants a hole there has a closed form. Driving straight ahead by $v\,\Delta t$, a static point at
# distance $D$ moves in the image exactly as far as the camera's translation makes it move. A car ahead that
# drives at $r$ times our speed only closes the gap by $(1 - r)\,v\,\Delta t$, and so moves in the image
# like a *static* point at distance $D/(1-r)$: twice as far for $r = 1/2$, infinitely far for $r = 1$. A
# static-world loss, minimised perfectly, therefore gives an Abs Rel of $r/(1-r)$ on the car, whatever
# the network.
#
# To see the loss do it, take the true pose and optimise the distance map itself, one value per pixel, on
# chapter 04's photometric loss (frames $t-1$ and $t+1$, per-pixel minimum, DSSIM and the adaptive robust
# term, clipping) plus its smoothness term. We start **at the true distance** (the sky at the maximum range,
# 100 m): a loss whose minimum is the truth leaves it there, so whatever moves away from it is the loss's own
# bias. The distance is $D = 100\,\mathrm{m} \cdot \sigma(s)$, as a network's sigmoid output (chapter 06).
# Abs Rel is computed with both distances capped at 40 m, the paper's protocol on WoodScape.
#
# Auto-masking is switched off here, to see the bias itself. It lets the *unwarped* source frames compete,
# and an object that moves little in the image matches them better than the static-world warp does:
# monodepth2 introduced it for objects that move with the camera. It drops a pixel only where the unwarped
# frame happens to be the better match, which depends on the object's texture and motion (the cell after the
# fit counts it for cars at three speeds); μ removes every dynamic object's pixels, whatever they look like.

# %%
MAX_RANGE, CAP = 100.0, 40.0
loss_function = PhotometricLoss(LossConfig(automask=False))
sources = [(pair.image_prev, pair.semantic_prev, pair.T_prev_from_current),
           (pair.image_next, pair.semantic_next, pair.T_next_from_current)]


def abs_rel(distance: torch.Tensor, where: torch.Tensor) -> float:
    """``mean |D − D*| / D*`` over ``where`` (and where the truth has a value), both capped at 40 m."""
    truth = pair.range_map
    used = where & (truth > 0)
    d, t = distance.clamp(max=CAP)[used], truth.clamp(max=CAP)[used]
    return float(((d - t).abs() / t).mean())


def photometric(distance: torch.Tensor, use_mu: bool):
    """Chapter 04's loss on frame t from t−1 and t+1 at ``distance``, with or without the mask μ."""
    reconstructions, valid, mask = [], [], None
    for image, _, T in sources:
        reconstructed, ok = view_synthesis(image, distance, T, camera)
        reconstructions.append(reconstructed)
        valid.append(ok)
    if use_mu:  # Eq. 7 with the ground-truth segmentation, warped at the current distance
        warped = [warp_labels(labels, distance, T, camera) for _, labels, T in sources]
        mask = dynamic_mask(pair.semantic, [w for w, _ in warped], [ok for _, ok in warped])
    return loss_function(pair.image, reconstructions, valid, mask=mask), mask


def fit_distance(use_mu: bool, steps: int = 120, lr: float = 0.02) -> tuple[torch.Tensor, list[float]]:
    """Adam on a per-pixel logit ``s`` of ``D = 100 m · σ(s)``, from the truth; returns D and the car's Abs Rel."""
    start = torch.where(pair.range_map > 0, pair.range_map, MAX_RANGE).clamp(max=0.99 * MAX_RANGE)
    logit = torch.logit(start / MAX_RANGE).requires_grad_(True)
    optimiser = torch.optim.Adam([logit, *loss_function.parameters()], lr=lr)
    history = []
    for _ in range(steps):
        distance = MAX_RANGE * torch.sigmoid(logit)
        result, _ = photometric(distance, use_mu)
        loss = result.loss + loss_function.config.smoothness_weight * smoothness_loss(distance, pair.image)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        history.append(abs_rel(distance.detach(), moving))
    return (MAX_RANGE * torch.sigmoid(logit)).detach(), history


started = time.perf_counter()
unmasked, unmasked_history = fit_distance(use_mu=False)
seconds = time.perf_counter() - started
static = ~moving & (pair.range_map > 0)
print(f"{seconds:.1f} s; Abs Rel on the car {abs_rel(unmasked, moving):.2f} (started at 0), "
      f"on the static pixels {abs_rel(unmasked, static):.2f}; the car's median distance "
      f"{unmasked[moving].median():.1f} m instead of {pair.range_map[moving].median():.1f} m")

# %%
def dropped_by_automask(p) -> float:
    """The share of the moving pixels where the unwarped frames beat the warp at the true distance."""
    with torch.no_grad():
        warps = [view_synthesis(image, p.range_map.clamp_min(0.1), T, p.camera)[0]
                 for image, T in ((p.image_prev, p.T_prev_from_current), (p.image_next, p.T_next_from_current))]
        result = PhotometricLoss(LossConfig())(p.image, warps, sources=[p.image_prev, p.image_next])
    return float((~result.masks.reprojection_wins & p.moving.unsqueeze(1)).sum() / p.moving.sum())


shares = {ratio: dropped_by_automask(render_pair(with_lead_vehicle(street, TIME, ahead=9.0, speed_ratio=ratio),
                                                 camera, TIME)) for ratio in (0.5, 0.7)}
shares[1.0] = dropped_by_automask(pair)
print("at the true distance, auto-masking drops " + ", ".join(
    f"{shares[ratio]:.0%} of the car's pixels at {ratio:.0%} of our speed" for ratio in (1.0, 0.7, 0.5)))


# %% [markdown]
# The car's distance runs away from the truth, and keeps growing with every step (the curve in section 4),
# while the static world stays close to the truth it started from (its small drift is the price of a free
# value per pixel, chapter 03's point). The rest of this chapter builds the remedy in the module
# `syndist.masking`.
#
# ## 2 · Warping the segmentation
#
# "We use the same projections as for the images and warp the segmentation masks (using nearest neighbour
# instead of bilinear sampling)": the warp is chapter 03's `view_synthesis`, called with `mode="nearest"` on
# the labels as a one-channel float image (float32 holds the ids 0–9 exactly), so the package has one
# projection for images, features and labels. Bilinear sampling would blend class ids: halfway between a
# person (4) and a motorcycle (8) lies "vehicles" (6). The warp needs no gradient, since μ is a constant of the
# loss.


# %%
#| default_exp masking
#| export
"""Dynamic objects in the photometric loss (chapter 07): segmentation warped between frames, SynDistNet's
dynamic-object mask ``μ`` (Eq. 7), and the detection of *moving* dynamic objects by the IoU of warped and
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
from syndist.validation import check_shape, check_tensor, value_checks_enabled

# WoodScape's class table is chapter 02's (syndist.woodscape): NUM_CLASSES ids, 0 void, 1 road, 2 lanemarks,
# 3 curb, 4 person, 5 rider, 6 vehicles, 7 bicycle, 8 motorcycle, 9 traffic_sign; DYNAMIC_CLASSES is the set
# S_DC of potentially dynamic classes of the paper's Eq. 7, the ones that can move: person, rider, vehicles,
# bicycle, motorcycle (4 to 8).
from syndist.woodscape import DYNAMIC_CLASSES, NUM_CLASSES


def check_labels(name: str, labels, sizes: dict[str, int] | None = None) -> dict[str, int]:
    """Require ``B×H×W`` integer labels with ids in ``0 … NUM_CLASSES − 1``; returns the sizes bound.

    The range check reads two numbers back from the device (``min`` and ``max``): one synchronisation,
    skipped inside ``syndist.validation.value_checks(False)`` (the training step's).

    Raises:
        ValueError: ``"labels: expected an integer tensor of class ids, got torch.float32"``, or
            ``"labels: expected class ids in 0…9, got 12"``, or a shape message from ``check_shape``.
    """
    check_tensor(name, labels)
    if labels.dtype == torch.bool or labels.is_floating_point() or labels.is_complex():
        raise ValueError(f"{name}: expected an integer tensor of class ids, got {labels.dtype}")
    bound = check_shape(name, labels, "B×H×W", sizes)
    if labels.numel() and value_checks_enabled():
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


# %% [markdown]
# Two checks. With the identity pose every pixel lands on itself whatever the distance, so the labels come
# back exactly. With the true distance and pose, the warped labels of frame $t-1$ are frame $t$'s own
# ground truth wherever the world is static and the point was visible in $t-1$ (not hidden behind
# something: chapter 03's `visible_in_source`); what disagrees are pixels on a class edge, where nearest
# sampling picks the neighbour.

# %%
warped_identity, valid_identity = warp_labels(pair.semantic, 1 + 50 * torch.rand_like(pair.range_map),
                                              torch.eye(4)[None], camera)
check(torch.equal(warped_identity[valid_identity[:, 0]], pair.semantic[valid_identity[:, 0]]),
      "the identity pose returns the labels exactly, for any distance")
warped_prev, valid_prev = warp_labels(pair.semantic_prev, pair.range_map, pair.T_prev_from_current, camera)
seen = valid_prev & ~moving & (pair.range_map > 0) & visible_in_source(
    pair.range_map, pair.range_prev, pair.T_prev_from_current, camera)
agreement = (warped_prev == pair.semantic)[seen[:, 0]].float().mean()
check(agreement >= 0.99, f"true distance and pose: {agreement:.2%} of the static visible pixels get their own label")

# %% [markdown]
# ## 3 · The mask μ, obvious and vectorised
#
# Eq. 7 read literally is a loop over pixels and, inside, a test of each frame's label against the set of
# dynamic classes. The first vectorisation most people write is one comparison per class,
# `(labels == 4) | (labels == 5) | …`, which reads every label map five times. The good one reads it once: a
# ten-entry boolean table indexed by the labels, `table[labels]`, one gather whatever the number of classes.
# A warped label where its warp is not valid (outside the source image or the lens's field of view) is a
# border copy, not an observation; the paper does not say what to do with it, and the course lets it make
# no pixel dynamic (the photometric loss already ignores that source there).
#
# The same tables give the detector of section 5: per image, the IoU of the dynamic pixels of $M_t$ and of
# the warped $M_{t'\to t}$. Klingner et al.'s implementation accumulates one confusion matrix over the warped
# source frames of an image before dividing, so the intersections and unions of $t-1$ and $t+1$ are summed
# first; an image with no dynamic pixel in any frame has no IoU (NaN).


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
    """SynDistNet's dynamic-object mask ``μ_t`` (paper, Eq. 7): 1 where the pixel is dynamic in no frame.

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
    The warp assumes a static world, so a dynamic object that stands still lands on itself (a high IoU, less
    the pixels lost at its edges) and a moving one lands beside itself (a low IoU).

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
def dynamic_mask_by_loops(target, warped, valid, classes=DYNAMIC_CLASSES) -> torch.Tensor:
    """Eq. 7 pixel by pixel: the obvious implementation."""
    B, H, W = target.shape
    mu = torch.ones(B, 1, H, W, dtype=torch.bool)
    for b in range(B):
        for i in range(H):
            for j in range(W):
                dynamic = int(target[b, i, j]) in classes
                for labels, ok in zip(warped, valid):
                    dynamic = dynamic or (bool(ok[b, 0, i, j]) and int(labels[b, i, j]) in classes)
                mu[b, 0, i, j] = not dynamic
    return mu


def dynamic_mask_per_class(target, warped, valid, classes=DYNAMIC_CLASSES) -> torch.Tensor:
    """One comparison per class and frame: vectorised, but reads each label map once per class."""
    dynamic = torch.zeros_like(target, dtype=torch.bool)
    for c in classes:
        dynamic |= target == c
        for labels, ok in zip(warped, valid):
            dynamic |= (labels == c) & ok[:, 0]
    return ~dynamic.unsqueeze(1)


warped_next, valid_next = warp_labels(pair.semantic_next, pair.range_map, pair.T_next_from_current, camera)
frames = ([warped_prev, warped_next], [valid_prev, valid_next])
small = (pair.semantic[:, 40:70, 60:100], [w[:, 40:70, 60:100] for w in frames[0]],
         [v[..., 40:70, 60:100] for v in frames[1]])  # a crop around the car: the loops are slow
check(torch.equal(dynamic_mask_by_loops(*small), dynamic_mask(*small)), "table lookup = Eq. 7 pixel by pixel")
check(torch.equal(dynamic_mask_per_class(pair.semantic, *frames), dynamic_mask(pair.semantic, *frames)),
      "table lookup = one comparison per class, on the whole image")

big = torch.randint(0, 10, (8, 256, 512)), [torch.randint(0, 10, (8, 256, 512)) for _ in range(2)]
big_valid = [torch.ones(8, 1, 256, 512, dtype=torch.bool)] * 2
timings = {}
for name, function in (("per class", dynamic_mask_per_class), ("table", dynamic_mask)):
    runs = []
    for _ in range(5):
        started = time.perf_counter()
        function(big[0], big[1], big_valid)
        runs.append(time.perf_counter() - started)
    timings[name] = float(np.median(runs))
print(f"a batch of 8 at 512×256, two sources: one comparison per class {1e3 * timings['per class']:.1f} ms, "
      f"table lookup {1e3 * timings['table']:.1f} ms (medians of 5, one thread)")


# %% [markdown]
# ## 4 · The failure fixed, and the paper's Fig. 3
#
# The same optimisation with μ: at every step the segmentations of $t-1$ and $t+1$ are warped at the
# current distance, Eq. 7 gives μ, and `PhotometricLoss(..., mask=μ)` leaves the masked pixels out (chapter
# 04's `mask` argument). The car's pixels then receive no photometric gradient at all; only the smoothness
# term reaches them, from their neighbours. Here the segmentation is the ground truth; in training it is
# the network's own prediction, the argmax of the semantic head without gradient (`segmentation_labels`), with
# the ground truth as an option for ablations.

# %%
masked, masked_history = fit_distance(use_mu=True)
errors = {"without μ": abs_rel(unmasked, moving), "with μ": abs_rel(masked, moving)}
print(f"Abs Rel on the moving car's {int(moving.sum())} pixels: without μ {errors['without μ']:.3f}, "
      f"with μ {errors['with μ']:.3f} ({errors['without μ'] / errors['with μ']:.0f}× lower); "
      f"static pixels {abs_rel(unmasked, static):.3f} and {abs_rel(masked, static):.3f}")
check(errors["with μ"] * 2 <= errors["without μ"], "μ makes the moving car's Abs Rel at least 2× lower")
check(abs(abs_rel(masked, static) - abs_rel(unmasked, static)) < 0.05, "and leaves the static world as it was")

# %%
#| echo: false
fig, ax = plt.subplots(figsize=(7, 2.8))
ax.plot(unmasked_history, label="without μ")
ax.plot(masked_history, label="with μ")
ax.set_xlabel("Adam step")
ax.set_ylabel("Abs Rel on the car (capped at 40 m)")
ax.set_title("Starting from the truth, the photometric loss drives the car away; μ stops it", fontsize=10)
ax.legend()
plt.tight_layout()
plt.show()


# %% [markdown]
# With μ the car still drifts, slowly: the smoothness term's gradient on its pixels is tiny, but Adam divides
# every parameter's step by the size of its own gradients, so a free value per pixel moves at the learning
# rate whatever pulls it. A network shares its weights across pixels and images, and fills the masked car
# from what it learned elsewhere, parked cars included.

# %% [markdown]
# The paper's Fig. 3, panels (a)–(h), for this pair at the end of the masked run: the dynamic objects of
# the target segmentation (b) and of the warped source segmentation (d) are accumulated into the mask (f),
# which removes them from the photometric error (e), giving (h). The source is frame $t-1$; the parked car
# on the left is dynamic too, and μ masks it like the driving one: telling the two apart is section 5.

# %%
#| echo: false
with torch.no_grad():
    projected, projected_valid = view_synthesis(pair.image_prev, masked, pair.T_prev_from_current, camera)
    error_map = loss_function.error(pair.image, projected)[0, 0] * projected_valid[0, 0]
    projected_labels, labels_valid = warp_labels(pair.semantic_prev, masked, pair.T_prev_from_current, camera)
    mu = dynamic_mask(pair.semantic, projected_labels, labels_valid)
panels = [
    ("(a) image $I_t$", as_rgb(pair.image), {}),
    ("(b) segmentation $M_t$", CLASS_COLOURS[pair.semantic[0].numpy()], {}),
    ("(c) projected image $\\hat I_{t-1\\to t}$", as_rgb(projected), {}),
    ("(d) projected segmentation $M_{t-1\\to t}$", CLASS_COLOURS[projected_labels[0].numpy()], {}),
    ("(e) photometric error", error_map.numpy(), {"cmap": "inferno", "vmin": 0, "vmax": 0.3}),
    ("(f) dynamic object mask μ", mu[0, 0].numpy(), {"cmap": "gray", "vmin": 0, "vmax": 1}),
    ("(g) distance estimate (1/m)", inverse_distance(masked), {"cmap": "magma", "vmin": 0, "vmax": 0.35}),
    ("(h) mask (f) applied on (e)", (error_map * mu[0, 0]).numpy(), {"cmap": "inferno", "vmin": 0, "vmax": 0.3}),
]
fig, axes = plt.subplots(4, 2, figsize=(8, 10.5))
for ax, (title, picture, style) in zip(axes.flat, panels):
    show(ax, picture, title, **style)
plt.tight_layout()
plt.show()


# %% [markdown]
# ## 5 · Parked or moving: the IoU and the fraction ε
#
# The warp assumes a static world. A parked car, warped with the right distance and pose, lands on itself:
# the dynamic pixels of $M_t$ and of $M_{t'\to t}$ overlap, up to the pixels lost at their edges. A driving
# car lands where a parked car would have been, beside its real position: the IoU drops. Klingner et al.
# rank the images by that IoU and mask the lowest fraction ε; the threshold is the ε-quantile of the IoUs
# logged during the previous epoch (in their code: `np.percentile(iou_log, 100·ε)` at the end of each
# epoch, an image masked when its IoU is below it). What neither paper states, and the course chose:
#
# - **When to start.** Klingner et al.'s code logs IoUs from epoch 15 by default (`--masking-from-epoch`)
#   and masks from the epoch after; SynDistNet does not say. The course logs IoUs from epoch
#   `start_epoch − 1` and masks from `start_epoch`, 12 by default (of SynDistNet's 17 epochs, where its
#   learning rate drops); `MaskingConfig` holds it.
# - **ε.** Klingner et al.'s default 0.1; their published training command instead lets the fraction fall
#   linearly to 0 over the masked epochs (`--masking-linear-increase`). The course keeps a fixed ε.
# - **Invalid warps** count in neither the IoU nor μ (section 3).
#
# `MovingObjectMasking` holds that state: `select(ious)` logs a batch's IoUs and returns the images to mask,
# `end_epoch()` turns the log into the next threshold; `moving_object_mask(μ, selected)` gives the loss μ for
# the selected images and all ones for the others. Below, thirteen pairs: four streets with parked cars only,
# the same four with a car ahead at 60 % of our speed, four of chapter 02's streets with their oncoming,
# crossing and leading traffic, and the pair of section 1. The distance is the true one, as a well-trained network's would be.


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
    An image is masked when its IoU is at or below the threshold: the ε fraction of images that agree least,
    and every image tied with the last of them. Ties matter at IoU = 0: early in training, or with small
    objects, more than ε of the images may have no overlap at all, and a strict "below" would then mask
    none. A NaN IoU (no dynamic pixel) is never logged or masked.

    Several processes (DistributedDataParallel): each logs its own images; before ``end_epoch`` every process
    calls ``gather()`` (or gathers ``log`` itself and calls ``merge``), so that all compute the same
    threshold from the IoUs of the whole epoch::

        masking.gather()      # all_gather_object of every process's log, then merge: a collective call
        masking.end_epoch()

    Args:
        epsilon: ``ε`` in [0, 1], the fraction of images masked (0.1 as Klingner et al.).
        start_epoch: the first epoch (counted from 0) that masks; the IoUs are needed from the epoch before,
            ``start_epoch − 1`` (see ``collecting``). The papers do not say; Klingner et al.'s code logs from
            epoch 15 and masks from 16, the course masks from 12 of SynDistNet's 17 epochs (its learning rate
            drops there).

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
            ``(B,)`` bool on the device of ``ious``: ``IoU ≤ threshold`` from ``start_epoch`` on, else false.
        """
        check_shape("ious", ious, "B")
        if not ious.is_floating_point():
            raise ValueError(f"ious: expected a floating-point tensor, got {ious.dtype}")
        ious = ious.detach()
        self._log.append(ious.flatten())
        if not self.active or self.epsilon == 0:  # ε = 0 masks nothing, not the one lowest IoU
            return torch.zeros_like(ious, dtype=torch.bool)
        return ious <= self.threshold  # NaN ≤ x is false: an image without dynamic pixels is never masked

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
def scene_ious(pair, distance: torch.Tensor | None = None) -> torch.Tensor:
    """The IoU of an image from its two neighbours, ground-truth labels warped at ``distance`` (the truth)."""
    distance = pair.range_map if distance is None else distance
    warped = [warp_labels(labels, distance, T, pair.camera)
              for labels, T in ((pair.semantic_prev, pair.T_prev_from_current),
                                (pair.semantic_next, pair.T_next_from_current))]
    return moving_iou(pair.semantic, [w for w, _ in warped], [v for _, v in warped])


scenes = {}
for seed in range(4):
    parked_street = World.generate(seed, duration=3.0, moving_objects=False, focus_time=TIME)
    scenes[f"parked {seed}"] = render_pair(parked_street, camera, TIME)
    scenes[f"slower car {seed}"] = render_pair(with_lead_vehicle(parked_street, TIME, ahead=9.0, speed_ratio=0.6),
                                               camera, TIME)
    scenes[f"traffic {seed}"] = sample_pair(camera, seed=seed + 10, with_next=True)
scenes["our speed"] = pair  # section 1's car
ious = torch.cat([scene_ious(p) for p in scenes.values()])  # (13,)
truly_moving = torch.tensor([bool(p.moving.any()) for p in scenes.values()])

masking = MovingObjectMasking(epsilon=1 / 6, start_epoch=1)  # the quantile is the third-lowest IoU of 13
masking.select(ious)  # epoch 0: log only
threshold = masking.end_epoch()
selected = masking.select(ious)  # epoch 1: the same images again, against last epoch's threshold
compare("threshold = np.quantile(log, ε)", threshold, np.quantile(ious[~ious.isnan()].double().numpy(), 1 / 6),
        atol=1e-12, rtol=0)
for name, iou, chosen in zip(scenes, ious.tolist(), selected.tolist()):
    print(f"{name:<14s} IoU {iou:.3f}{'  masked' if chosen else ''}")
far_car = scene_ious(pair, torch.where(moving, MAX_RANGE, pair.range_map)).item()
print(f"section 1's car believed at 100 m instead of 3 m: IoU {far_car:.3f} instead of {ious[-1]:.3f}")
check(bool(truly_moving[selected].all()) and int(selected.sum()) == 3,
      "the three images at or below the quantile (ε = 1/6 of 13 images) all contain moving objects")
check(bool((ious[~truly_moving] > threshold).all()), "no image with only parked cars and standing people is masked")

# %%
#| echo: false
order = torch.argsort(ious)
fig, ax = plt.subplots(figsize=(9, 3))
colours = ["C3" if truly_moving[i] else "C0" for i in order]
ax.bar(range(len(order)), ious[order].numpy(), color=colours,
       edgecolor=["k" if selected[i] else "none" for i in order], linewidth=1.5)
ax.axhline(threshold, color="k", ls="--", lw=1)
ax.text(-0.4, threshold + 0.02, f"ε-quantile, ε = 1/6: {threshold:.2f}", ha="left", va="bottom", fontsize=8)
ax.set_xticks(range(len(order)), [list(scenes)[i] for i in order], rotation=35, ha="right", fontsize=8)
ax.set_ylabel("IoU of dynamic pixels")
ax.set_ylim(0, 1.02)
ax.legend(handles=[Patch(color="C3", label="has moving objects (ground truth)"),
                   Patch(color="C0", label="parked and standing only"),
                   Patch(fc="w", ec="k", label="masked (at or below the threshold)")], fontsize=8, loc="upper left")
ax.set_title("Parked cars land on themselves; most driving ones do not", fontsize=10)
plt.tight_layout()
plt.show()

# %% [markdown]
# The parked streets do not reach an IoU of 1: at 160×120 pixels a pedestrian 20 m away is a few pixels
# wide, and nearest sampling at its edges and the points of frame $t$ hidden in $t-1$ (occlusion edges) cost
# it a large share of them. But they stay well above the streets with a moving car: a car at 60 % of our
# speed, 3 m ahead, lands beside itself. The streets with traffic vary: an oncoming car far away moves
# little in the image, a crossing one a lot. The weak spot is the car of section 1, at our speed: 3 m ahead
# and near the focus of expansion, it is where the static warp moves pixels least, so between two frames at
# 30 Hz it lands nearly on itself, and its IoU stays near the parked scenes', far above the threshold. (It
# hardly depends on the distance believed: near the focus of expansion a static point moves little whatever
# its distance.) That car is the case auto-masking catches (section 1); with ε = 0.1 over the many images
# of an epoch, μ takes the objects that clearly move.


# %% [markdown]
# ## 6 · In training: one step, checkpoints and several processes
#
# In a training step the pieces come together in this order: the segmentations of $t-1$, $t$ and $t+1$
# (`segmentation_labels` of the semantic head's logits, or the ground truth), the sources' warped at the
# predicted distance, μ and the IoU per image, the selection, and the mask the photometric loss takes. Here
# with the pair of section 1, its ground-truth labels and its true distance, and a made-up log of a previous
# epoch.

# %%
step_masking = MovingObjectMasking(epsilon=0.1, start_epoch=0)
step_masking.select(torch.tensor([0.9, 0.8, 0.95, 0.7, 0.85]))  # the previous epoch's IoUs, made up
step_masking.end_epoch()
distance = pair.range_map.clamp_min(0.1)  # what the network predicts, in training
warped = [warp_labels(labels, distance, T, camera) for _, labels, T in sources]  # no gradient
mu = dynamic_mask(pair.semantic, [w for w, _ in warped], [ok for _, ok in warped])
selected_now = step_masking.select(moving_iou(pair.semantic, [w for w, _ in warped], [ok for _, ok in warped]))
with torch.no_grad():
    reconstructions = [view_synthesis(image, distance, T, camera) for image, _, T in sources]
    step = loss_function(pair.image, [r for r, _ in reconstructions], [ok for _, ok in reconstructions],
                         mask=moving_object_mask(mu, selected_now))
check(bool(selected_now.all()) and not bool(step.masks.counted[moving].any()),
      f"the pair is selected (IoU {step_masking.log[-1]:.2f} < {step_masking.threshold:.2f}) and its car is out")

# %% [markdown]
# The threshold and the running log are training state: `state_dict()` holds plain numbers and one float64
# tensor, so a checkpoint read with `torch.load(weights_only=True)` restores them, in the middle of an epoch
# too. With DistributedDataParallel each process sees its own shard of the images and logs its own IoUs; the
# quantile must be taken over all of them, or every process would mask by a different threshold. Before
# `end_epoch()` every process calls `gather()`, which runs `torch.distributed.all_gather_object` on the logs
# and `merge`s them (in one process it does nothing). The quantile does not depend on the order of the
# values, so all processes compute the same threshold.

# %%
import io

halves = [MovingObjectMasking(epsilon=masking.epsilon, start_epoch=1) for _ in range(2)]
halves[0].select(ious[:5])  # what process 0 saw this epoch
halves[1].select(ious[5:])  # and process 1
gathered = [h.log for h in halves]  # what all_gather_object hands to every process
for h in halves:
    h.merge(gathered)
check(halves[0].end_epoch() == halves[1].end_epoch() == threshold, "two processes, one threshold: the single one's")

buffer = io.BytesIO()
torch.save({"masking": masking.state_dict()}, buffer)
buffer.seek(0)
resumed = MovingObjectMasking(epsilon=masking.epsilon, start_epoch=1)
resumed.load_state_dict(torch.load(buffer, weights_only=True)["masking"])
check(torch.equal(resumed.select(ious), selected) and resumed.threshold == threshold,
      "a checkpoint read with weights_only=True restores the threshold and the epoch")
print(masking.state_dict())


# %% [markdown]
# ## Summary
#
# - A car at the ego speed moves in the image like a static point at infinity; a car at $r$ times our speed
#   like one $1/(1-r)$ times as far. A static-world photometric loss, started at the truth, drives such a car
#   away towards the far range (Abs Rel printed above, distances capped at 40 m).
# - `warp_labels` warps a segmentation through the very projection of the images (`view_synthesis`,
#   `mode="nearest"`): exact for the identity pose, and the target's own labels on static visible pixels with
#   the true distance and pose.
# - `dynamic_mask` is the paper's Eq. 7 over any number of warped sources, with one table lookup per frame;
#   it agrees with a loop over pixels and with one comparison per class. With μ, the car's pixels leave the
#   loss and keep their distance.
# - `moving_iou` per image, `MovingObjectMasking` for the ε-quantile of the previous epoch (Klingner et al.):
#   parked cars keep high IoUs and stay in the loss, cars that clearly move fall below the threshold (a car
#   at our speed right ahead does not: auto-masking catches it). Its state goes
#   into checkpoints, and its log is gathered across processes before the quantile.
#
# ## References
#
# - V. Ravi Kumar, M. Klingner, S. Yogamani, S. Milz, T. Fingscheidt, P. Mäder. *SynDistNet: Self-Supervised
#   Monocular Fisheye Camera Distance Estimation Synergized with Semantic Segmentation for Autonomous
#   Driving.* WACV 2021 (Sec. 3.4, Eq. 7, Fig. 3; Table 2, "Mask").
# - M. Klingner, J.-A. Termöhlen, J. Mikolajczyk, T. Fingscheidt. *Self-Supervised Monocular Depth
#   Estimation: Solving the Dynamic Object Problem by Semantic Guidance* (SGDepth). ECCV 2020 (the IoU-based
#   detection of moving objects, the fraction ε, masking from a chosen epoch; defaults from its public code,
#   github.com/ifnspector/SGDepth).
# - C. Godard, O. Mac Aodha, M. Firman, G. Brostow. *Digging into Self-Supervised Monocular Depth Estimation*
#   (monodepth2). ICCV 2019 (auto-masking of objects that move with the camera).
#
# ## Exercise
#
# `exercises/07_dynamic_objects.py`: write Eq. 7 for one warped source and the IoU of dynamic pixels from
# scratch, graded against a pixel-by-pixel count.
