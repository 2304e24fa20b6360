"""Where on the image the ablation's networks get far distances wrong: for every finished run of a
`syndist ablate` folder that still holds its checkpoint, camera by camera on the test split, the median of
predicted ÷ true distance of the far pixels (true distance 10-40 m) in bands of the angle θ between a
pixel's ray and the camera's optical axis, and the share of the squared error those pixels carry
(chapter 10, section 6).

    python scripts/ablation_far_field.py runs/ablation --out results/ablation/far_field.json

A front or rear camera looks along the direction of travel: a static point at distance d seen at angle θ
from that direction moves by about t·sin θ / d between two frames (t the distance driven), so near the
optical axis (the focus of expansion) far points barely move, and the photometric loss says little about
their distance. The bands show how far each run's prediction drifts there. Writes the JSON with the command
and commit that made it; the checkpoints stay where they are.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import torch

from syndist.checkpoint import latest_checkpoint, load_model
from syndist.pipeline import build_dataset, make_loader

ANGLE_EDGES_DEG = (0.0, 20.0, 40.0, 60.0, 80.0, 100.0)
FAR = (10.0, 40.0)


def ratios_by_angle(pred: torch.Tensor, truth: torch.Tensor, theta: torch.Tensor,
                    edges_deg=ANGLE_EDGES_DEG, far=FAR) -> dict:
    """The far pixels' median of ``pred / truth`` in each band of ``theta``, and their share of the error.

    Args:
        pred, truth: N×1×H×W distances, metres (``truth`` 0 where unknown).
        theta: N×1×H×W angle of each pixel's ray from the optical axis, radians.
        edges_deg: the bands' edges, degrees; a band holds ``lo ≤ θ < hi``.
        far: the true distances counted as far, metres (``lo ≤ truth < hi``).

    Returns:
        ``{"bands": [{"deg": [lo, hi], "pixels": share of the far pixels, "median_ratio": …}, …],
        "far_share_of_squared_error": …}`` over the pixels with ``0 < truth < far[1]``; a band without a
        far pixel has ``median_ratio`` None.
    """
    known = (truth > 0) & (truth < far[1])
    far_pixels = known & (truth >= far[0])
    error = (pred.clamp(max=far[1]) - truth) ** 2
    degrees = torch.rad2deg(theta)
    bands = []
    for lo, hi in zip(edges_deg, edges_deg[1:]):
        band = far_pixels & (degrees >= lo) & (degrees < hi)
        ratio = (pred[band] / truth[band]).median().item() if band.any() else None
        bands.append({"deg": [lo, hi], "pixels": band.sum().item() / max(far_pixels.sum().item(), 1),
                      "median_ratio": ratio})
    share = error[far_pixels].sum().item() / max(error[known].sum().item(), 1e-12)
    return {"bands": bands, "far_share_of_squared_error": share}


def run_far_field(run: Path, data: Path | None, split: str = "test") -> dict | None:
    """``ratios_by_angle`` of one run's newest checkpoint, for each of its cameras on ``split``; None for a
    network without a distance head (the segmentation-only row)."""
    checkpoint = latest_checkpoint(run)
    model, config = load_model(checkpoint)
    if not config.model.use_distance_head:
        return None
    model.eval()
    result = {"checkpoint": checkpoint.name}
    for camera in config.data.cameras:
        data_config = dataclasses.replace(config.data, cameras=(camera,), min_speed_kmh=0.0,
                                          root=str(data) if data is not None else config.data.root)
        dataset = build_dataset(data_config, split, neighbours=False)
        preds, truths, thetas = [], [], []
        with torch.no_grad():
            for batch in make_loader(dataset, batch_size=8):
                preds.append(model(batch["image"])["distance"])
                truths.append(batch["distance_gt"])
                thetas.append(torch.arccos(batch["camera"].rays()[:, 2:3].clamp(-1, 1)))
        result[camera] = ratios_by_angle(torch.cat(preds), torch.cat(truths), torch.cat(thetas))
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ablation", type=Path, help="a `syndist ablate --out` folder with checkpoints")
    parser.add_argument("--data", type=Path, default=None, help="the benchmark folder (default: the runs')")
    parser.add_argument("--split", default="test")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    runs = {}
    for metrics in sorted(args.ablation.glob("runs/*/seed_*/metrics.json")):
        run = metrics.parent
        if latest_checkpoint(run) is None:
            continue
        key = f"{run.parent.name}/{run.name}"
        result = run_far_field(run, args.data, args.split)
        if result is None:
            continue
        runs[key] = result
        front = result.get("FV")
        if front:
            print(key, "FV far/true by θ band:", [None if b["median_ratio"] is None else round(b["median_ratio"], 2)
                                                 for b in front["bands"]], flush=True)
    if not runs:
        sys.exit(f"{args.ablation}: no finished run with a checkpoint")
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    out = {"command": " ".join(["python", "scripts/ablation_far_field.py", *(argv or sys.argv[1:])]),
           "commit": commit, "split": args.split, "far_m": list(FAR), "angle_edges_deg": list(ANGLE_EDGES_DEG),
           "runs": runs}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
