"""Draw every figure the package makes into docs/gallery/ (small PNGs, 80 dpi).

Run from the repository root: ``python docs/gallery/make_gallery.py`` (about a minute; the
first run also compiles the numerical kernels). ``docs/gallery.md`` shows the files and the
command behind each.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import ocbounce  # noqa: E402
from formulations import muscle2005, point_mass, ronsse2010  # noqa: E402
from ocbounce.studies.reproduce import reproduce  # noqa: E402
from ocbounce.studies.sweep import SweepSpec, plot_sweep, sweep  # noqa: E402

HERE = Path(__file__).resolve().parent
DPI = 80


def small(path: Path) -> None:
    """The PNG with an adaptive palette of 128 colours (a third of the bytes)."""
    from PIL import Image

    with Image.open(path) as im:
        im = im.convert("RGB").quantize(colors=128, method=Image.Quantize.MEDIANCUT)
    im.save(path, optimize=True)


def save(fig, name: str) -> None:
    """One gallery PNG."""
    fig.savefig(HERE / name, dpi=DPI)
    small(HERE / name)
    print(f"  {name}")


def shrink(src: Path, name: str) -> None:
    """A figure a study wrote (at 150 dpi) as a gallery PNG at :data:`DPI`."""
    from PIL import Image

    with Image.open(src) as im:
        w, h = im.size
        im.convert("RGB").resize((w * DPI // 150, h * DPI // 150), Image.LANCZOS).save(
            HERE / name)
    small(HERE / name)
    print(f"  {name}")


def main() -> None:
    t0 = time.perf_counter()
    for name, problem in [("point_mass", point_mass.build("g7")),
                          ("ronsse2010", ronsse2010.build("g4")),
                          ("muscle2005", muscle2005.build("g7"))]:
        save(ocbounce.solve(problem, backend="lqg").plot(), f"solution_{name}.png")
    trial = ocbounce.simulate(gravity="g7", impacts=100, seed=0)
    save(trial.plot(), "trial.png")
    save(trial.plot(window=None), "trial_whole.png")
    comp = ocbounce.compare(ronsse2010.build("g4"))
    save(comp.plot(), "comparison.png")
    save(comp.plot(reference="osqp"), "comparison_osqp.png")
    with tempfile.TemporaryDirectory() as tmp:
        rep = reproduce(Path(tmp) / "r", impacts=100, n_jobs=1, progress=False)
        for f in rep.figures:
            shrink(f, f"reproduce_{f.name}")
        spec = SweepSpec(parameters={"n_vel": [0.04, 0.08, 0.12]}, gravities=("g4", "g7"),
                         replicates=2, impacts=60)
        runs = sweep(spec, Path(tmp) / "s", n_jobs=1, progress=False)
        save(plot_sweep(runs, "n_vel"), "sweep_n_vel.png")
    print(f"done in {time.perf_counter() - t0:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
