"""Print the counts of the bad-input property test (tests/test_fuzz.py) as a table.

Usage::

    python benchmarks/fuzz_report.py                  # every family, 2,000 examples
    python benchmarks/fuzz_report.py --fast           # physics/formulation/problem, 300
    python benchmarks/fuzz_report.py --examples 300 --families solve,cli

The cases are derandomized: the same command prints the same counts (up to timing: a call
near its deadline may land on either side of it). Each faulty outcome is listed once per
target and message.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import fuzz_inputs as F  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=None)
    ap.add_argument("--families", default=None,
                    help=f"comma-separated among {', '.join(F.FAMILIES)}")
    ap.add_argument("--fast", action="store_true", help="the default-run subset")
    args = ap.parse_args()
    families = tuple(args.families.split(",")) if args.families else (
        F.FAST_FAMILIES if args.fast else tuple(F.FAMILIES))
    n = args.examples or (300 if args.fast else 2000)
    t0 = time.perf_counter()
    if set(families) - set(F.FAST_FAMILIES):
        F.warm_up()
    c = F.run_fuzz(n, families)
    print(c.report(limit=200))
    print(f"\nfamilies {', '.join(families)}; {n} examples requested; "
          f"{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
