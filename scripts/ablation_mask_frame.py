"""One training frame of an ablation run as the dynamic-object mask μ saw it: the image, the predicted
segmentation of frames t and t−1 warped into t, the pixels μ removes, and the photometric error with and
without them (chapter 10's figure of the mask acting).

    python scripts/ablation_mask_frame.py RUN --out results/ablation/mask_frame

RUN is a finished `syndist ablate` run folder of a row with the mask (its newest checkpoint is used); the
frame is the middle frame of the first drive behind a car at the ego speed in the benchmark's training
split (or --frame NAME). Writes OUT.png and OUT.json (the run, the checkpoint's step, the frame, the moving
IoU, the share of pixels μ removes, the mean photometric error inside and outside them, and the command and
commit that made the files).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from syndist.ablation import panel_frames  # noqa: E402
from syndist.checkpoint import latest_checkpoint, load_checkpoint
from syndist.config import TrainConfig, config_from_dict
from syndist.data import collate  # noqa: E402
from syndist.geometry import invert_pose, view_synthesis  # noqa: E402
from syndist.losses import dssim  # noqa: E402
from syndist.masking import dynamic_mask, moving_iou, segmentation_labels, warp_labels  # noqa: E402
from syndist.objective import SynDistObjective
from syndist.pipeline import build_dataset


def mask_frame(run: Path, frame: str | None, split: str = "train") -> tuple[dict, dict]:
    """The arrays of the figure and the figures of the JSON, for ``frame`` of ``split``."""
    state = load_checkpoint(latest_checkpoint(run))
    config = config_from_dict(TrainConfig, state["config"])
    objective = SynDistObjective(config)
    objective.load_state_dict(state["objective"])
    objective.eval()
    root = Path(config.data.root)
    frame = frame or next(iter(panel_frames(root, split, 1)), None)
    if frame is None:
        sys.exit(f"{root}/{split}.txt: no frame to show")
    dataset = build_dataset(config.data, split)
    batch = collate([dataset[dataset.names.index(frame)]])
    with torch.no_grad():
        out = objective.network(torch.cat([batch["image"], batch["image_prev"]]))
        labels = segmentation_labels(out["semantic"])
        labels_t, labels_prev = labels[:1], labels[1:]
        distance = out["distance"][:1]
        T, _ = objective.camera_motion(batch["image_prev"], batch["image"], batch["displacement"], batch["camera"])
        T_t_prev = invert_pose(T)  # points of frame t into frame t−1
        warped, valid = warp_labels(labels_prev, distance, T_t_prev, batch["camera"])
        mu = dynamic_mask(labels_t, warped, valid)  # 1×1×H×W, true where kept
        iou = float(moving_iou(labels_t, warped, valid)[0])
        reconstructed, seen = view_synthesis(batch["image_prev"], distance, T_t_prev, batch["camera"])
        target = batch["image"]  # chapter 04's photometric error: 0.85·DSSIM + 0.15·L1, channels averaged
        error = 0.85 * dssim(target, reconstructed).mean(1) + 0.15 * (target - reconstructed).abs().mean(1)
    error, removed, seen = error[0].numpy(), ~mu[0, 0].numpy(), seen[0, 0].numpy()
    arrays = {"image": batch["image"][0].permute(1, 2, 0).numpy(), "labels_t": labels_t[0].numpy(),
              "warped": warped[0].numpy(), "removed": removed, "error": np.where(seen, error, np.nan)}
    inside, outside = removed & seen, ~removed & seen
    figures = {"run": str(run), "step": int(state["step"]), "frame": frame, "split": split, "moving_iou": iou,
               "removed_share": float(removed.mean()),
               "error_removed": float(error[inside].mean()) if inside.any() else None,
               "error_kept": float(error[outside].mean())}
    return arrays, figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a finished ablation run folder of a row with the mask")
    parser.add_argument("--out", type=Path, required=True, help="output path without extension")
    parser.add_argument("--frame", default=None, help="the sample's name (default: a lead-car drive's middle frame)")
    parser.add_argument("--split", default="train", help="the split the frame comes from (default: train)")
    args = parser.parse_args()
    arrays, figures = mask_frame(args.run, args.frame, args.split)
    fig, axes = plt.subplots(1, 4, figsize=(13, 2.3))
    axes[0].imshow(arrays["image"])
    axes[0].set_title(f"frame t ({figures['frame']})", fontsize=8)
    for ax, key, title in ((axes[1], "labels_t", "predicted segmentation, t"),
                           (axes[2], "warped", "segmentation of t−1 warped into t")):
        ax.imshow(arrays[key], cmap="tab10", vmin=0, vmax=9, interpolation="nearest")
        ax.set_title(title, fontsize=8)
    shown = np.ma.masked_where(arrays["removed"], arrays["error"])
    axes[3].imshow(shown, cmap="magma", vmin=0, vmax=np.nanpercentile(arrays["error"], 99))
    axes[3].imshow(np.ma.masked_where(~arrays["removed"], arrays["removed"]), cmap="cool", alpha=0.9)
    axes[3].set_title(f"photometric error; μ removes {100 * figures['removed_share']:.1f} % (cyan)", fontsize=8)
    for ax in axes:
        ax.axis("off")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out.with_suffix(".png"), dpi=90)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip() or None
    figures.update(command=" ".join(["python", *sys.argv]), commit=commit)
    args.out.with_suffix(".json").write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")
    print(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
