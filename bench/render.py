"""Benchmark of the ray caster (syndist.world, appendix A).

Prints the median (and min) over several renders of the WoodScape FV camera:

- frames per second at 256×128 with the default anti-aliasing (2×2 sub-pixel rays at edges);
- seconds for one 1280×966 frame with the same settings;
- for the baseline measured in the same run: supersampling every pixel (``adaptive=False``), and the
  obvious vectorised ray caster without culling (every ray against every primitive) at 64×48.

Timings vary with the load of the computer: medians over several runs, and the thread count, are printed.
Run with ``.venv/bin/python bench/render.py``.
"""


import torch
from _timing import timed

from syndist import woodscape
from syndist.world import raycast, renderer


def every_pair(prims: raycast.Primitives, origin: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """Nearest hit of every ray (3×H×W) against every primitive, no culling: the obvious vectorisation."""
    flat = directions.reshape(3, 1, -1)
    best = torch.full((flat.shape[2],), raycast.MISS)
    for kind in (raycast.BOX, raycast.CYLINDER_Z, raycast.CYLINDER_Y):
        rows = (prims.kind == kind).nonzero()[:, 0]
        d = tuple(flat[k].expand(len(rows), -1) for k in range(3))
        best = torch.minimum(best, raycast.primitive_hits(kind, origin - prims.centre[rows], d, prims, rows).amin(0))
    return best


def main() -> None:
    world = renderer.World.generate(seed=0, duration=3.0, focus_time=1.5)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; world: {len(world.static)} static "
          f"primitives, {len(world.agents)} agents")
    small = renderer.View.of(woodscape.woodscape_camera("FV", 256, 128))
    median, best = timed(lambda: renderer.render(world, small, 1.5), repeats=21)
    print(f"256×128, 2×2 at edges:       {1 / median:6.1f} frames/s (median of 21; best {1 / best:.1f}; aim ≥ 20)")
    full_small = renderer.View.of(woodscape.woodscape_camera("FV", 256, 128), adaptive=False)
    median_full, _ = timed(lambda: renderer.render(world, full_small, 1.5), repeats=11)
    print(f"256×128, 2×2 every pixel:    {1 / median_full:6.1f} frames/s (baseline; adaptive is "
          f"{median_full / median:.1f}× faster)")
    large = renderer.View.of(woodscape.woodscape_camera("FV", 1280, 966))
    median, best = timed(lambda: renderer.render(world, large, 1.5), repeats=5)
    print(f"1280×966, 2×2 at edges:      {median:6.2f} s per frame (median of 5; best {best:.2f} s; aim < 2 s)")
    camera = woodscape.woodscape_camera("FV", 64, 48)
    pose = world.world_from_camera(camera, 1.5).float()
    directions = torch.einsum("ij,jhw->ihw", pose[0, :3, :3], camera.rays()[0])
    prims = world.primitives_at(1.5)
    bundled, _ = timed(lambda: raycast.trace(prims, pose[:, :3, 3], directions[None]), repeats=7)
    obvious, _ = timed(lambda: every_pair(prims, pose[0, :3, 3], directions), repeats=3)
    print(f"64×48 geometry, {len(prims)} primitives: every pair {obvious * 1e3:.0f} ms, bundles "
          f"{bundled * 1e3:.0f} ms ({obvious / bundled:.0f}× faster)")


if __name__ == "__main__":
    main()
