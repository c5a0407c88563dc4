"""Benchmark: the first run of each documented first job, cold (nothing compiled) and warm.

Each job runs in a fresh Python process twice, both with the same new, empty temporary
``NUMBA_CACHE_DIR``: the first run compiles every kernel it calls (a fresh install), the second
loads them from that cache (every later run). For each run this prints the wall seconds of the
whole process (interpreter start, imports, the job), the CPU seconds of the process (user +
system: on a loaded machine the wall time is mostly waiting), the seconds the job itself took,
and the compilation account of :func:`ocbounce.numerics.jit.compile_breakdown` (seconds by
kernel, inclusive of the kernels each one compiled first), which the child prints as JSON.

Jobs:

* ``solve``: ``ocbounce solve --backend lqg --gravity 9.81`` (the command line, as the README's
  first step runs it);
* ``sensory``: the cycle with the sensory channel,
  ``ronsse2010.build(gravity="g7", sensory_delay="apparatus",
  sensory_noise={"position": 0.002, "velocity": 0.02})`` solved by ``lqg``;
* ``simulate``: ``ocbounce.simulate`` of a short trial (hook: ``--jobs simulate``);
* ``floor``: the least a warm run of ``solve`` can cost with these dependencies: importing
  numpy, SciPy's linalg, CasADi and click, then calling one trivial numba kernel loaded from
  its cache (numba's import and the set-up of its compiler at the first cached load are most
  of it). ``solve``'s warm run is printed against it.

Run:  python benchmarks/bench_first_run.py [--jobs solve,sensory] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_PRELUDE = """
import json, sys, time
t0 = time.perf_counter()
"""

_EPILOGUE = """
from ocbounce.numerics import jit
print("@@FIRST_RUN@@" + json.dumps({"job_seconds": time.perf_counter() - t0,
                                     "compile_seconds": jit.compile_seconds(),
                                     "breakdown": jit.compile_breakdown()}), file=sys.stderr)
"""

JOBS: dict[str, str] = {
    "solve": """
from ocbounce.cli import main
try:
    main(["solve", "--backend", "lqg", "--gravity", "9.81"], standalone_mode=False)
except SystemExit:
    pass
""",
    "sensory": """
import ocbounce
from formulations import ronsse2010
p = ronsse2010.build(gravity="g7", sensory_delay="apparatus",
                     sensory_noise={"position": 0.002, "velocity": 0.02})
sol = ocbounce.solve(p, backend="lqg")
print(sol)
""",
    "simulate": """
import ocbounce
from formulations import ronsse2010
tr = ocbounce.simulate(ronsse2010.build(gravity="g7"), impacts=20, seed=0)
print(tr.status)
""",
    "floor": """
import numpy as np, scipy.linalg, casadi, click
from numba import njit

@njit(cache=True)
def total(a):
    s = 0.0
    for x in a:
        s += x
    return s

print(total(np.ones(3)))
""",
}


def run_child(job: str, cache: str) -> dict:
    """One run of ``job`` in a fresh process with ``NUMBA_CACHE_DIR=cache``."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache, OCBOUNCE_QUIET_COMPILE="1",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    env.pop("PYTHONDONTWRITEBYTECODE", None)  # an installed package has its byte code
    script = Path(cache) / f"job_{job}.py"  # a file: numba caches only kernels of files
    script.write_text(_PRELUDE + JOBS[job] + _EPILOGUE)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, str(script)], cwd=ROOT, env=env,
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"{job} failed:\n{proc.stdout}\n{proc.stderr}")
    line = [ln for ln in proc.stderr.splitlines() if ln.startswith("@@FIRST_RUN@@")][-1]
    out = json.loads(line[len("@@FIRST_RUN@@"):])
    out["wall_seconds"] = wall
    out["cpu_seconds"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", default="solve,floor,sensory",
                    help="comma-separated: " + ", ".join(JOBS))
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args(argv)
    results: dict[str, dict] = {}
    for job in [j.strip() for j in args.jobs.split(",") if j.strip()]:
        if job not in JOBS:
            ap.error(f"unknown job {job!r}; one of {', '.join(JOBS)}")
        with tempfile.TemporaryDirectory(prefix="ocbounce-first-run-") as cache:
            cold = run_child(job, cache)
            warm = run_child(job, cache)
        results[job] = {"cold": cold, "warm": warm}
        print(f"{job}")
        for name, r in (("cold", cold), ("warm", warm)):
            print(f"  {name}: wall {r['wall_seconds']:7.2f} s   cpu {r['cpu_seconds']:7.2f} s   "
                  f"job {r['job_seconds']:7.2f} s   compiling {r['compile_seconds']:6.2f} s")
        print("  compile breakdown (cold, seconds by kernel, inclusive):")
        for kern, sec in cold["breakdown"].items():
            print(f"    {sec:7.2f}  {kern}")
    if "solve" in results and "floor" in results:
        w, f = results["solve"]["warm"], results["floor"]["warm"]
        print(f"warm solve against the floor: wall {w['wall_seconds']:.2f} / "
              f"{f['wall_seconds']:.2f} s = {w['wall_seconds'] / f['wall_seconds']:.2f}x, "
              f"cpu {w['cpu_seconds']:.2f} / {f['cpu_seconds']:.2f} s = "
              f"{w['cpu_seconds'] / f['cpu_seconds']:.2f}x")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
