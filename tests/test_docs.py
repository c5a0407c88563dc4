"""The documentation cannot rot: every example runs, and the site builds without a warning."""

import math
import os
import re
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "docs" / "examples").glob("*.py"))


@pytest.mark.slow
@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_runs(path, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    from ocbounce.backends import base

    before = dict(base._REGISTRY)
    try:
        runpy.run_path(str(path), run_name="__main__")
    finally:  # an example may register a backend
        base._REGISTRY.clear()
        base._REGISTRY.update(before)


def test_examples_exist():
    assert len(EXAMPLES) >= 5


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """The site, built as the docs are published: strict, without a warning, offline (the
    build fetches nothing: MathJax is shipped, the cross-references are the site's own)."""
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d",
                        str(out)], cwd=ROOT, capture_output=True, text=True, env=env,
                       timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "WARNING" not in r.stderr, r.stderr
    return out


@pytest.mark.slow
def test_docs_build_strict(site):
    api = (site / "api" / "index.html").read_text()
    assert "admissible_impact_times" in api  # the docstrings were rendered


# --- the API reference renders its docstrings: roles, math --------------------------------------

RAW_RST = (":class:`", ":func:`", ":meth:`", ":attr:`", ":mod:`", ":data:`", ":exc:`",
           ":math:`", ".. math::")


def test_no_page_shows_raw_restructuredtext(site):
    pages = sorted(site.rglob("*.html"))
    assert len(pages) >= 8
    for page in pages:
        text = page.read_text()
        found = {m: text.count(m) for m in RAW_RST if m in text}
        assert not found, f"{page.relative_to(site)}: {found}"


def test_cross_references_link_and_math_is_marked_for_mathjax(site):
    api = (site / "api" / "index.html").read_text()
    # :meth:`summary` in CycleSolution.to_json, resolved in its scope, links the method
    assert 'href="#ocbounce.results.solution.CycleSolution.summary"' in api
    # :class:`~ocbounce.errors.OutputError` shows its last component only, as a link
    assert '#ocbounce.errors.OutputError"><code>OutputError</code></a>' in api
    # a name the site does not document (pandas) stays code, without a dead link
    assert "<code>pandas.DataFrame</code>" in api
    # Eq 7's .. math:: block (paper_cost_terms is not on the page; the ball module's are)
    assert api.count('<div class="arithmatex">') >= 5
    assert api.count('<span class="arithmatex">') >= 20


def test_the_tutorial_page_links_the_notebook_the_site_ships(site):
    assert 'href="../tutorial.ipynb"' in (site / "tutorial" / "index.html").read_text()
    assert (site / "tutorial.ipynb").read_bytes() == (ROOT / "docs" / "tutorial.ipynb")\
        .read_bytes()
    assert '<div class="arithmatex">' in (site / "model" / "index.html").read_text()  # Eq 7


def test_mathjax_is_shipped_and_loaded_by_every_page(site):
    js = site / "javascripts" / "mathjax" / "tex-svg-full.js"
    assert js.stat().st_size > 1_000_000  # the whole of MathJax, not a stub or a link
    for page in ("index.html", "api/index.html", "model/index.html"):
        text = (site / page).read_text()
        assert "javascripts/mathjax-config.js" in text and "mathjax/tex-svg-full.js" in text
        assert "https://" not in "".join(ln for ln in text.splitlines() if "<script" in ln)


def _ext():
    import importlib.util

    spec = importlib.util.spec_from_file_location("rst_docstrings",
                                                  ROOT / "docs" / "_ext" / "rst_docstrings.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_docstring_conversion():
    import griffe

    ext = _ext()
    mod = griffe.Module("pkg")
    cls = griffe.Class("Thing", parent=mod)
    mod.set_member("Thing", cls)
    meth = griffe.Function("go", parent=cls)
    cls.set_member("go", meth)
    other = griffe.Function("stop", parent=cls)
    cls.set_member("stop", other)
    out = ext.convert("See :meth:`stop`, :class:`~a.b.C`, :func:`x <a.f>`, :math:`x^2`.",
                      meth)
    assert '<autoref identifier="pkg.Thing.stop" optional><code>stop()</code></autoref>' in out
    assert '<autoref identifier="a.b.C" optional><code>C</code></autoref>' in out
    assert '<autoref identifier="a.f" optional><code>x</code></autoref>' in out
    assert "$x^2$" in out
    text = "Eq 7:\n\n.. math::\n    Q = a\n        + b\n\nThe weights."
    assert ext.convert(text, meth) == "Eq 7:\n\n$$\nQ = a\n    + b\n$$\n\nThe weights."
    assert ext.convert("Inline:\n.. math:: x = 1\nnext", meth) == \
        "Inline:\n\n$$\nx = 1\n$$\n\nnext"


# --- the README's commands and code work as shown ----------------------------------------------

README = (ROOT / "README.md").read_text()
_FENCE = re.compile(r"```(?P<lang>\w*)\n(?P<body>.*?)```", re.S)


def _readme_commands() -> list[str]:
    cmds = []
    for m in _FENCE.finditer(README):
        if m["lang"] not in ("bash", ""):
            continue
        for line in m["body"].splitlines():
            line = line.split("  #")[0].strip()
            part = line.split("&& ")[-1]
            if part.startswith("ocbounce "):
                cmds.append(part)
    return cmds


# Commands that take minutes at the README's sizes run here at small ones (the README's
# options come first; click takes the last value given).
_SMALL = {"simulate": ["--impacts", "20"], "reproduce": ["--impacts", "20", "--gravity", "g7",
                                                         "--jobs", "1"],
          "fit": ["--impacts", "20", "--gravity", "g7", "--seed", "0"]}


def _small_sweep(tmp_path):
    """examples/sweep.toml cut to one gravity, one replicate and 20 impacts."""
    text = (ROOT / "examples" / "sweep.toml").read_text()
    for pattern, repl in [(r"(?m)^gravities = \[.*?\]", 'gravities = ["g7"]'),
                          (r"(?m)^replicates = \d+", "replicates = 1"),
                          (r"(?m)^impacts = \d+", "impacts = 20")]:
        text, n = re.subn(pattern, repl, text)
        assert n == 1, pattern
    (tmp_path / "examples").mkdir()
    (tmp_path / "examples" / "sweep.toml").write_text(text)


def test_the_readme_shows_a_command_for_every_backend():
    cmds = _readme_commands()
    for backend in ("lqg", "collocation", "osqp"):
        assert any(f"solve --backend {backend}" in c for c in cmds), backend
    assert {c.split()[1] for c in cmds} >= {"solve", "compare", "simulate", "reproduce",
                                            "sweep", "fit", "backends"}


@pytest.mark.slow
@pytest.mark.parametrize("command", _readme_commands())
def test_readme_command_runs(command, tmp_path, monkeypatch):
    import shlex

    from click.testing import CliRunner

    from ocbounce.cli import main

    monkeypatch.chdir(tmp_path)
    args = shlex.split(command)[1:]
    name = next(a for a in args if not a.startswith("-"))
    if name == "sweep":
        _small_sweep(tmp_path)
        args += ["--jobs", "1"]
    args += _SMALL.get(name, [])
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, f"{command}: {res.output}"


def _numbers_close(shown: str, printed: str) -> bool:
    a, b = shown.split(), printed.split()
    if len(a) != len(b):
        return False
    for x, y in zip(a, b, strict=True):
        if x == y:
            continue
        try:  # the printed digits, to 1e-4 relative: a numerical change of the solver shows
            if not math.isclose(float(x), float(y), rel_tol=1e-4):
                return False
        except ValueError:
            return False
    return True


def test_the_readme_output_is_what_the_command_prints():
    from click.testing import CliRunner

    from ocbounce.cli import main

    block = next(m["body"] for m in _FENCE.finditer(README) if m["lang"] == "text")
    shown = [ln for ln in block.splitlines() if not ln.startswith("setup/solve")]
    res = CliRunner().invoke(main, ["solve", "--backend", "lqg", "--gravity", "g7"])
    printed = [ln for ln in res.stdout.splitlines() if not ln.startswith("setup/solve")]
    assert len(shown) == len(printed)
    for s, p in zip(shown, printed, strict=True):
        assert _numbers_close(s, p), (s, p)


def test_readme_python_runs(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    blocks = [m["body"] for m in _FENCE.finditer(README) if m["lang"] == "python"]
    assert len(blocks) >= 3
    code = "\n".join(blocks).replace("impacts=846", "impacts=30")  # fast, same calls
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)
    assert ns["sol"].success
    assert "force_rate" in {t.name for t in ns["problem2"].cost_terms}


def test_the_example_sweep_config_loads_and_is_shown():
    from ocbounce.studies.sweep import check_spec, load_spec

    spec = load_spec(ROOT / "examples" / "sweep.toml")
    runs = check_spec(spec)
    n_sets = math.prod(len(v) for v in spec.parameters.values())
    assert len(runs) == n_sets * len(spec.gravities) * spec.replicates
    assert '--8<-- "examples/sweep.toml"' in (ROOT / "docs" / "reproduction.md").read_text()
