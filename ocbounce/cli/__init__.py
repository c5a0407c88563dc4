"""The ``ocbounce`` command line: thin commands over the public API.

Exit codes are those of :class:`ocbounce.exitcodes.ExitCode`; an input error prints one line
(``Error: invalid NAME=VALUE: ...``) and no traceback. The group and what the commands share
are in :mod:`ocbounce.cli._common`; the commands in :mod:`ocbounce.cli.solving` (``backends``,
``solve``, ``simulate``) and :mod:`ocbounce.cli.studies` (``compare``, ``sweep``, ``fit``,
``reproduce``). Each imports the solvers when it runs, not when the command line starts.
"""

from ocbounce.cli import solving, studies
from ocbounce.cli._common import CommandError, _parse_value, is_quiet, log, main
from ocbounce.cli.solving import SOLVE_JSON_UNITS, solve_json
from ocbounce.cli.studies import compare_json

__all__ = ["main", "CommandError", "is_quiet", "log", "solve_json", "compare_json",
           "SOLVE_JSON_UNITS", "solving", "studies", "_parse_value"]

if __name__ == "__main__":  # pragma: no cover
    main()
