"""Copy the small outputs of a `syndist ablate` run into the repository (never its checkpoints).

    python scripts/ablation_results.py runs/ablation_laptop results/ablation

writes results.json, results.csv and results.md (with the run folder's absolute path replaced by the
path given on the command line) and the seed-0 panels, for chapter 10 to read.

    python scripts/ablation_results.py --tables results/ablation

rewrites results/ablation/results.md from its results.json with the current table writer
(syndist.ablation.markdown_tables), as `syndist ablate` would write it for the same runs.
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, nargs="?", help="the ablation folder (syndist ablate --out)")
    parser.add_argument("out", type=Path, nargs="?", help="where the small outputs go (results/ablation)")
    parser.add_argument("--seed", default="0", help="seed whose panels are copied (default: 0)")
    parser.add_argument("--tables", type=Path, default=None, metavar="OUT",
                        help="only rewrite OUT/results.md from OUT/results.json")
    args = parser.parse_args()
    if args.tables is not None:
        from syndist.ablation import markdown_tables

        results = json.loads((args.tables / "results.json").read_text(encoding="utf-8"))
        (args.tables / "results.md").write_text(markdown_tables(results), encoding="utf-8")
        print(f"wrote {args.tables / 'results.md'}")
        return
    if args.run is None or args.out is None:
        parser.error("expected the ablation folder and the output folder, or --tables OUT")
    results = json.loads((args.run / "results.json").read_text(encoding="utf-8"))
    written = str(args.run.resolve())
    text = json.dumps(results, indent=2, sort_keys=True).replace(written, str(args.run))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(text + "\n", encoding="utf-8")
    for name in ("results.csv", "results.md"):
        shutil.copyfile(args.run / name, args.out / name)
    (args.out / "panels").mkdir(exist_ok=True)
    for panel in sorted((args.run / "panels").glob(f"*_seed{args.seed}.png")):
        shutil.copyfile(panel, args.out / "panels" / panel.name)
    print(f"wrote {args.out}: {len(results['runs'])} rows")


if __name__ == "__main__":
    main()
