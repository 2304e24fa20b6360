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
# # Exercise 02 · a new primitive, and odometry from the vehicle files
#
# **Part 1.** Chapter 02's ray caster intersects boxes and cylinders in closed form, branch-free. Add a
# sphere. A ray $\mathbf x(t) = \mathbf q + t\,\mathbf d$ (origin $\mathbf q$ relative to the sphere's
# centre, any non-zero $\mathbf d$) meets the sphere $|\mathbf x| = r$ where
#
# $$a t^2 + 2 b t + c = 0, \qquad a = \mathbf d\cdot\mathbf d,\quad b = \mathbf q\cdot\mathbf d,\quad
#   c = \mathbf q\cdot\mathbf q - r^2 .$$
#
# Write `sphere_hits(q, d, radius)`: for N rays (``q``, ``d``: N×3) and N radii, the **first positive**
# $t$ at which each ray enters its sphere, and `MISS` (= 1e30) where it does not (the ray passes by, or the
# sphere is behind). Every origin is outside its sphere. Use tensor operations only (no Python loop, no
# `if` on values); `torch.where` is fine.
#
# **Part 2.** The WoodScape vehicle files hold strings: `timestamp` in microseconds and `ego_speed` in
# km/h. Write `displacement(previous, current)`: the metres driven between the two frames, from the mean
# of the two speeds times the time between them (the paper's scale from speed × time). Convert the units
# yourself: while the check runs your function, the package's `syndist.losses.displacement_from_speed` and
# `WoodScapeDataset.displacement` refuse to be called.

# %%
import json
import tempfile
from pathlib import Path

import torch

from syndist import writers
from syndist.grading import check, compare, forbid

MISS = 1e30


def sphere_hits(q: torch.Tensor, d: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """First positive ray parameter at which rays q + t·d (N×3 each) enter spheres of ``radius`` (N,)
    centred at the origin; ``MISS`` where they do not."""
    ### BEGIN SOLUTION
    a = (d * d).sum(1)
    b = (q * d).sum(1)
    c = (q * q).sum(1) - radius**2
    disc = b * b - a * c
    t = (-b - disc.clamp_min(0).sqrt()) / a
    return torch.where((disc >= 0) & (t > 0), t, torch.full_like(t, MISS))
    ### END SOLUTION


def displacement(previous: dict, current: dict) -> float:
    """Metres driven between two frames from their WoodScape vehicle files (dicts of strings)."""
    ### BEGIN SOLUTION
    dt = (float(current["timestamp"]) - float(previous["timestamp"])) * 1e-6  # µs → s
    speed = 0.5 * (float(current["ego_speed"]) + float(previous["ego_speed"])) / 3.6  # km/h → m/s
    return speed * dt
    ### END SOLUTION


# %% [markdown]
# ## Check
#
# Part 1 is compared with brute force: march along each ray in 0.5 mm steps and take the first sample
# inside the sphere (some rays point away from their sphere, and the rays are not of unit length). Part 2 is
# compared with the ground-truth pose of a rendered drive: on straight driving the camera moves exactly as
# far as the vehicle.

# %%
generator = torch.Generator().manual_seed(0)
q = torch.randn(300, 3, generator=generator) * 4
radius = torch.rand(300, generator=generator) + 0.5
outside = q.norm(dim=1) > radius + 0.01
q, radius = q[outside], radius[outside]
direction = -q + 2.0 * torch.randn(q.shape, generator=generator)  # roughly towards the sphere ...
direction[:40] = -direction[:40]  # ... but for the first 40, which point away from it
direction = direction / direction.norm(dim=1, keepdim=True)
length = 0.5 + 1.5 * torch.rand(len(q), 1, generator=generator)
d = direction * length  # rays of length 0.5 to 2: t is in metres divided by the length
metres = torch.arange(0, 12.0, 5e-4)
inside = (q[:, None] + metres[None, :, None] * direction[:, None]).norm(dim=-1) <= radius[:, None]
marched = torch.where(inside.any(1), metres[inside.float().argmax(1)], torch.tensor(MISS))  # metres, or MISS
got = sphere_hits(q, d, radius)
check(torch.equal(got < 1e6, marched < 1e6), f"hit or miss, like brute force, on all {len(q)} rays")
hit = marched < 1e6
check(hit.sum() > 20 and (~hit).sum() > 20, "the rays include both hits and misses")
compare("first hit, t × |d| (m)", got[hit] * length[hit, 0], marched[hit], atol=6e-4, rtol=0)  # one 0.5 mm step

scratch = tempfile.TemporaryDirectory()  # removed when the kernel stops
folder = Path(scratch.name)
writers.generate_dataset(writers.GenerateConfig(out=folder, sequences=1, frames=3, width=48, height=32,
                                                cameras=("FV",), supersample=1, speed_variation=0.2, seed=4))
no_shortcuts = forbid("syndist.losses.displacement_from_speed", "syndist.data.WoodScapeDataset.displacement")
for k in range(3):
    name = f"{k:05d}_FV.json"
    previous = json.loads((folder / "vehicle_data" / "previous_images" / name).read_text())
    current = json.loads((folder / "vehicle_data" / "rgb_images" / name).read_text())
    pose = torch.tensor(json.loads((folder / "pose_gt" / name).read_text())["T_prev_from_current"])
    with no_shortcuts:  # the package's displacement refuses to be called while yours runs
        driven = displacement(previous, current)
    compare(f"displacement of sample {k}", driven, pose[:3, 3].norm(), atol=0, rtol=1e-4)
print("Well done: a sphere for the ray caster, and metric scale from the speedometer.")
