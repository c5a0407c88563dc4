"""Benchmark: the wall time of the test suite from a cold kernel cache, whole and quick.

Runs the README's test command (``python -m pytest -n auto``) and its quick subset
(``python -m pytest -n auto -m "not slow"``), each in a fresh process with an empty temporary
``NUMBA_CACHE_DIR`` (so every numerical kernel compiles, as on a fresh machine), from the
repository root, and prints the wall seconds of each beside its target (on 2 cores: the whole
suite <= 5 min, the quick subset <= 60 s). The test run's own output goes to a log file in the
temporary folder, whose path is printed when a run fails.

Run:  python benchmarks/bench_suite.py [--only full|quick] [--dry-run]

``--dry-run`` prints the commands (and the environment they get) without running them.
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SUITES = {
    "full": ([sys.executable, "-m", "pytest", "-n", "auto"], 300.0),
    "quick": ([sys.executable, "-m", "pytest", "-n", "auto", "-m", "not slow"], 60.0),
}
"""``name -> (command, target wall seconds on 2 cores)``; the commands of the README."""


def run(name: str, command: list[str], dry_run: bool) -> float | None:
    """Wall seconds of ``command`` with an empty kernel cache (``None`` for a dry run)."""
    with tempfile.TemporaryDirectory(prefix=f"ocbounce-{name}-") as tmp:
        cache = Path(tmp) / "numba_cache"
        cache.mkdir()
        env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
        if dry_run:
            print(f"{name}: cd {shlex.quote(str(ROOT))} && NUMBA_CACHE_DIR={cache} "
                  f"{shlex.join(command)}")
            return None
        log = Path(tmp) / "pytest.log"
        t0 = time.perf_counter()
        with open(log, "w") as out:
            code = subprocess.run(command, cwd=ROOT, env=env, stdout=out,
                                  stderr=subprocess.STDOUT).returncode
        wall = time.perf_counter() - t0
        if code != 0:
            kept = Path(tempfile.gettempdir()) / f"ocbounce-bench-{name}.log"
            kept.write_text(log.read_text())
            print(f"{name}: pytest exited with {code}; its output: {kept}", file=sys.stderr)
        return wall


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", choices=sorted(SUITES), default=None,
                    help="Run one of the two (default: both, the quick subset first).")
    ap.add_argument("--dry-run", action="store_true",
                    help="Print the commands without running them.")
    args = ap.parse_args(argv)
    names = [args.only] if args.only else ["quick", "full"]
    rows = []
    for name in names:
        command, target = SUITES[name]
        wall = run(name, command, args.dry_run)
        if wall is not None:
            rows.append((name, wall, target))
    if rows:
        print(f"{'suite':6s} {'wall s':>8s} {'target s':>9s}  cold kernel cache, "
              f"{os.cpu_count()} cores")
        for name, wall, target in rows:
            verdict = "ok" if wall <= target else "over"
            print(f"{name:6s} {wall:8.1f} {target:9.0f}  {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
