"""Copy the small outputs of a `syndist ablate` folder into the repository (never its checkpoints), and
rewrite the tables from them with the current code.

    python scripts/ablation_results.py runs/ablation results/ablation

copies each finished run's metrics.json, config.yaml and log.jsonl (runs/ROW/seed_K/), the folder's
meta.json, baselines.json and baselines_lead.json, and the seed-0 panels, then rewrites results.json,
results.csv and results.md of the destination (syndist.ablation.write_results). A run without metrics.json
(still training, or interrupted) is not copied: `syndist ablate --out results/ablation` with the same rows
and seeds trains it there, skipping the runs that are.

    python scripts/ablation_results.py --tables results/ablation

only rewrites results.json, results.csv and results.md of results/ablation from its runs.
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path

RUN_FILES = ("metrics.json", "config.yaml", "log.jsonl")
FOLDER_FILES = ("meta.json", "baselines.json", "baselines_lead.json")


def copy_small_outputs(source: Path, out: Path, seed: str = "0") -> list[Path]:
    """The finished runs' small files and the folder's own, from ``source`` into ``out``; returns the runs."""
    copied = []
    for metrics in sorted(source.glob("runs/*/seed_*/metrics.json")):
        run = metrics.parent
        target = out / run.relative_to(source)
        target.mkdir(parents=True, exist_ok=True)
        for name in RUN_FILES:
            if (run / name).is_file():
                shutil.copyfile(run / name, target / name)
        copied.append(target)
    for name in FOLDER_FILES:
        if (source / name).is_file():
            shutil.copyfile(source / name, out / name)
    (out / "panels").mkdir(parents=True, exist_ok=True)
    for panel in sorted((source / "panels").glob(f"*_seed{seed}.png")):
        shutil.copyfile(panel, out / "panels" / panel.name)
    return copied


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, nargs="?", help="the ablation folder (syndist ablate --out)")
    parser.add_argument("out", type=Path, nargs="?", help="where the small outputs go (results/ablation)")
    parser.add_argument("--seed", default="0", help="seed whose panels are copied (default: 0)")
    parser.add_argument("--tables", type=Path, default=None, metavar="OUT",
                        help="only rewrite OUT's results.json, results.csv and results.md from its runs")
    args = parser.parse_args()
    from syndist.ablation import write_results

    if args.tables is not None:
        results = write_results(args.tables)
        print(f"wrote {args.tables}: {sum(len(s) for s in results['runs'].values())} runs")
        return
    if args.run is None or args.out is None:
        parser.error("expected the ablation folder and the output folder, or --tables OUT")
    copied = copy_small_outputs(args.run, args.out, args.seed)
    results = write_results(args.out)
    print(f"copied {len(copied)} finished runs into {args.out}; "
          f"{sum(len(s) for s in results['runs'].values())} runs in its results.json")


if __name__ == "__main__":
    main()
