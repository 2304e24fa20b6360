"""The learning curve of a training run: its log as CSV and a figure, beside the baselines' Abs Rel.

    python scripts/learning_curve.py runs/demo --metrics runs/demo/metrics.json [--results results/demo]

Reads RUN/log.jsonl (written by `syndist train`) and, with --metrics, the table of `syndist evaluate
--baselines`; writes learning_curve.csv and learning_curve.png into RUN, and with --results also copies them
there with metrics.json and provenance.json (the command, the commit, the steps reached): the small files the
book's chapter 09 reads.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

COLUMNS = ["step", "seconds", "images_per_s", "loss", "photometric", "smoothness", "semantic", "val_abs_rel",
           "val_rmse", "val_a1", "val_miou", "val_photometric"]


def read_log(run: Path) -> list[dict]:
    """One row per logged step, the validation measures on the rows of the steps that were evaluated."""
    rows: dict[int, dict] = {}
    for line in (run / "log.jsonl").read_text(encoding="utf-8").splitlines():
        record = json.loads(line)
        row = rows.setdefault(record["step"], {"step": record["step"]})
        if "eval" in record:
            row.update({f"val_{k}": record["eval"].get(k) for k in ("abs_rel", "rmse", "a1", "miou", "photometric")})
        else:
            row.update({k: record.get(k) for k in COLUMNS if k in record})
    return [rows[s] for s in sorted(rows)]


def plot(rows: list[dict], metrics: dict | None, path: Path) -> None:
    fig, (ax_loss, ax_rel) = plt.subplots(1, 2, figsize=(10, 3.6))
    steps = [r["step"] for r in rows if r.get("loss") is not None]
    ax_loss.plot(steps, [r["loss"] for r in rows if r.get("loss") is not None], label="total (weighted)")
    ax_loss.plot(steps, [r["photometric"] for r in rows if r.get("loss") is not None], label="photometric")
    ax_loss.set(xlabel="step", ylabel="training loss", title="training loss")
    ax_loss.legend()
    evaluated = [r for r in rows if r.get("val_abs_rel") is not None]
    ax_rel.plot([r["step"] for r in evaluated], [r["val_abs_rel"] for r in evaluated], "o-", label="SynDistNet (val)")
    if metrics:
        styles = {"constant": ("constant median", "--"), "row_median": ("per-row median", ":")}
        for name, (label, style) in styles.items():
            if name in metrics:
                ax_rel.axhline(metrics[name]["abs_rel"], color="grey", linestyle=style, label=f"{label} (test)")
        if "model" in metrics:
            ax_rel.axhline(metrics["model"]["abs_rel"], color="C0", linestyle="-", alpha=0.4,
                           label="SynDistNet, last step (test)")
    ax_rel.set(xlabel="step", ylabel="Abs Rel (40 m cap)", title="distance error")
    ax_rel.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def draw_predictions(predictions: Path, data: Path, path: Path, count: int = 3) -> None:
    """Image, ground truth and predicted distance (0-40 m) of the first ``count`` predicted images."""
    import cv2
    import numpy as np

    from syndist.data import crop_box
    from syndist.woodscape import WOODSCAPE_CROPS

    names = sorted(p.name.replace("_distance_raw.png", "") for p in predictions.glob("*_distance_raw.png"))
    names = names[:: max(1, len(names) // count)][:count]
    fig, axes = plt.subplots(len(names), 3, figsize=(9, 1.6 * len(names)), squeeze=False)
    for row, name in zip(axes, names):
        raw = cv2.imread(str(predictions / f"{name}_distance_raw.png"), cv2.IMREAD_UNCHANGED) / 256.0
        image = cv2.imread(str(data / "rgb_images" / f"{name}.png"))[..., ::-1]
        gt = cv2.imread(str(data / "distance_gt" / f"{name}.png"), cv2.IMREAD_UNCHANGED) / 256.0
        left, top, width, height = crop_box(WOODSCAPE_CROPS[name.split("_")[-1]], image.shape[1], image.shape[0])
        image, gt = (a[top:top + height, left:left + width] for a in (image, gt))  # what the network saw
        row[0].imshow(image)
        row[1].imshow(np.where(gt > 0, gt, np.nan), cmap="magma_r", vmin=0, vmax=40)
        row[2].imshow(raw, cmap="magma_r", vmin=0, vmax=40)
        for ax, title in zip(row, (name, "ground truth", "SynDistNet")):
            ax.set(title=title, xticks=[], yticks=[])
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="the run folder")
    parser.add_argument("--metrics", type=Path, default=None, help="metrics JSON of syndist evaluate --baselines")
    parser.add_argument("--results", type=Path, default=None, help="also copy the small outputs here")
    parser.add_argument("--command", default="make demo", help="the command that made the run (for provenance)")
    parser.add_argument("--commit", default=None, help="the commit that made the run (default: HEAD)")
    parser.add_argument("--predictions", type=Path, default=None,
                        help="`syndist predict` output folder: also draw predictions.png of three images")
    parser.add_argument("--data", type=Path, default=None, help="the dataset the predictions are of")
    args = parser.parse_args(argv)
    rows = read_log(args.run)
    with open(args.run / "learning_curve.csv", "w", newline="", encoding="utf-8") as file:
        writer = csv.DictWriter(file, fieldnames=COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    metrics = json.loads(args.metrics.read_text(encoding="utf-8")) if args.metrics else None
    plot(rows, metrics, args.run / "learning_curve.png")
    if args.results:
        args.results.mkdir(parents=True, exist_ok=True)
        for name in ("learning_curve.csv", "learning_curve.png"):
            shutil.copy(args.run / name, args.results / name)
        for name in ("point_cloud.npz", "point_cloud.json"):  # scripts/demo_point_cloud.py's, when made
            if (args.run / name).is_file():
                shutil.copy(args.run / name, args.results / name)
        if metrics:
            shutil.copy(args.metrics, args.results / "metrics.json")
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
        commit = args.commit or head
        last = [r for r in rows if r.get("seconds") is not None]
        provenance = {"command": args.command, "commit": commit, "steps": rows[-1]["step"] if rows else 0,
                      "seconds": last[-1]["seconds"] if last else None, "python": sys.version.split()[0]}
        (args.results / "provenance.json").write_text(json.dumps(provenance, indent=2) + "\n", encoding="utf-8")
    if args.predictions and args.data:
        draw_predictions(args.predictions, args.data, (args.results or args.run) / "predictions.png")
    print(f"learning curve: {args.run / 'learning_curve.png'} ({len(rows)} rows)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
