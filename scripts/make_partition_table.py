"""Regenerate the spline table of log Z(α) that appendix D stores in ``syndist.robust_loss``.

    python scripts/make_partition_table.py           # print the table (the Python literal)
    python scripts/make_partition_table.py --check   # exit 1 if the stored table differs from a fresh one
    python scripts/make_partition_table.py --write   # rewrite the table in book/d_log_partition.py

After ``--write``, run ``syndist export`` so that the package sees the new table. The numbers come from
``syndist.robust_loss.make_partition_table`` (trapezoidal quadrature of exp(−ρ) after x = sinh s); see appendix D
(``book/d_log_partition.py``), section 2, for the method.
"""

import argparse
import re
import sys
from pathlib import Path

from syndist import robust_loss

CHAPTER = Path(__file__).resolve().parents[1] / "book" / "d_log_partition.py"
BLOCK = re.compile(r"(# <partition-table>[^\n]*\n)(.*?)(# </partition-table>)", re.DOTALL)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    action = parser.add_mutually_exclusive_group()
    action.add_argument("--check", action="store_true", help="compare the stored table with a fresh one")
    action.add_argument("--write", action="store_true", help="write a fresh table into appendix D")
    args = parser.parse_args()
    table = robust_loss.make_partition_table()
    if args.check:
        stored = robust_loss._PARTITION_TABLE
        worst = max((abs(a - b) for row, fresh in zip(stored, table) for a, b in zip(row, fresh)), default=float("inf"))
        ok = len(stored) == len(table) and worst <= 1e-12
        verdict = "ok" if ok else "DIFFERENT"
        print(f"{verdict}: {len(stored)} stored knots, {len(table)} fresh, max |diff| = {worst:.3g}")
        return 0 if ok else 1
    source = robust_loss.partition_table_source(table)
    if args.write:
        text = CHAPTER.read_text()
        if not BLOCK.search(text):
            print(f"{CHAPTER}: no '# <partition-table>' block found", file=sys.stderr)
            return 1
        CHAPTER.write_text(BLOCK.sub(lambda m: m.group(1) + source + m.group(3), text, count=1))
        print(f"wrote {len(table)} knots into {CHAPTER}; now run `syndist export`")
        return 0
    print(source, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
