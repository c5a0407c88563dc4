"""``import ocbounce`` is light: the heavy dependencies load on first use of a name that needs
them, and every public name still imports from the package."""

import subprocess
import sys

import ocbounce

HEAVY = ("scipy", "casadi", "numba", "pandas", "matplotlib", "osqp")


def _modules_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys\n"
                          "print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))"],
                         capture_output=True, text=True, check=True)
    return set(out.stdout.split())


def test_import_loads_no_heavy_dependency():
    loaded = _modules_after("import ocbounce")
    assert not loaded & set(HEAVY), sorted(loaded & set(HEAVY))


def test_every_public_name_imports_and_is_listed():
    for name in ocbounce.__all__:
        assert getattr(ocbounce, name) is not None, name
        assert name in dir(ocbounce)
    from ocbounce import CycleProblem, Status, available_backends, solve  # noqa: F401

    assert "lqg" in available_backends()


def test_an_unknown_name_is_an_attribute_error():
    import pytest

    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        ocbounce.nope  # noqa: B018


def test_the_command_line_starts_without_the_solvers():
    # `ocbounce --help` and a command's --help load click and the ground floor only; each
    # command imports what it needs when it runs
    loaded = _modules_after("from click.testing import CliRunner\nfrom ocbounce.cli import main\n"
                            "CliRunner().invoke(main, ['--help'])\n"
                            "CliRunner().invoke(main, ['solve', '--help'])")
    assert not loaded & {*HEAVY, "numpy"}, sorted(loaded & {*HEAVY, "numpy"})
