"""The options of the ``osqp`` backend."""

from __future__ import annotations

import contextlib
import ctypes
import io
import math
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from ocbounce._validate import option_bool, option_choice, option_float, option_int, option_mapping
from ocbounce.errors import ProblemError


@dataclass(frozen=True)
class OSQPOptions:
    """Options of the ``osqp`` backend.

    Parameters
    ----------
    dt
        Time step of the ZOH grid (s), as in ``lqg``.
    cost_discretization
        ``"per_step"`` or ``"exact"``, as in ``lqg``.
    impact_time
        Solve for this fixed impact time (rounded to the grid) instead of searching.
    search
        ``"bound"`` (default): branch and bound over the grid horizons with the unconstrained
        Riccati optimum and the Lagrangian dual bounds as lower bounds (exact over the grid,
        see the module docstring); ``"coarse_to_fine"``: every ``max(stride, n/20)``-th of the
        ``n`` grid horizons, then around the best one with strides shrinking fivefold (~40-60
        QPs, not certified); ``"exhaustive"``: every horizon.
    stride
        Smallest coarse stride (grid steps).
    eps_abs
        OSQP's absolute tolerance, also Clarabel's absolute gap and feasibility tolerances
        (see the module docstring for why these defaults).
    eps_rel
        OSQP's relative tolerance, also Clarabel's relative gap tolerance.
    max_iter
        OSQP's iteration limit; Clarabel's is ``min(max_iter, 500)``.
    polishing
        OSQP's solution polishing (off by default: see the module docstring).
    qp_solver
        ``"auto"`` (default): Clarabel (interior point) for a QP with inequality rows, OSQP
        (ADMM, see the module docstring for its starts) for one without, and Clarabel for
        a QP on which OSQP has not converged after ``switch_iter`` iterations and for every
        later QP of the search; ``"osqp"`` or ``"clarabel"`` for every QP.
    switch_iter
        See ``qp_solver``. With ``max_iter <= switch_iter`` OSQP's own limit applies and a QP
        that reaches it ends ``MAX_ITER``.
    dual_bounds
        Use the Lagrangian dual bounds in ``search="bound"`` (False: the unconstrained bounds
        only, as a comparison).
    objective_scale
        Factor on ``P`` and ``q`` inside the QP solver; default: ``1 / max|P|``.
    ignore_noise
        Solve the deterministic problem although the statement has signal-dependent noise.
    mpc_resolve_every
        For the closed-loop controller: re-solve the MPC every this many steps.
    max_time
        Wall-time limit of the whole solve (s); a search that reaches it ends ``TIME_LIMIT``.
    settings
        Further OSQP settings, passed through (known OSQP setting names only; those set by
        the options above are refused here).
    """

    dt: float = 0.002
    cost_discretization: Literal["per_step", "exact"] = "per_step"
    impact_time: float | None = None
    search: Literal["bound", "coarse_to_fine", "exhaustive"] = "bound"
    stride: int = 10
    eps_abs: float = 1e-10
    eps_rel: float = 1e-10
    max_iter: int = 100000
    polishing: bool = False
    qp_solver: Literal["auto", "osqp", "clarabel"] = "auto"
    switch_iter: int = 2000
    dual_bounds: bool = True
    objective_scale: float | None = None
    ignore_noise: bool = False
    mpc_resolve_every: int = 10
    max_time: float = 60.0
    settings: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        option_float("dt", self.dt, positive=True)
        option_choice("cost_discretization", self.cost_discretization, ("per_step", "exact"))
        option_float("impact_time", self.impact_time, positive=True, allow_none=True)
        option_choice("search", self.search, ("bound", "coarse_to_fine", "exhaustive"))
        option_int("stride", self.stride, minimum=1)
        option_float("eps_abs", self.eps_abs, positive=True, maximum=1.0)
        option_float("eps_rel", self.eps_rel, positive=True, maximum=1.0)
        option_int("max_iter", self.max_iter, minimum=1)
        option_bool("polishing", self.polishing)
        option_choice("qp_solver", self.qp_solver, ("auto", "osqp", "clarabel"))
        option_int("switch_iter", self.switch_iter, minimum=1)
        option_bool("dual_bounds", self.dual_bounds)
        option_float("objective_scale", self.objective_scale, positive=True, allow_none=True)
        option_bool("ignore_noise", self.ignore_noise)
        option_int("mpc_resolve_every", self.mpc_resolve_every, minimum=1)
        option_float("max_time", self.max_time, positive=True)
        owned = {"eps_abs": "eps_abs", "eps_rel": "eps_rel", "max_iter": "max_iter",
                 "polishing": "polishing", "time_limit": "max_time", "verbose": None}
        object.__setattr__(self, "settings", option_mapping(
            "settings", self.settings, known=OSQP_SETTINGS, forbidden=owned))
        for k, v in self.settings.items():
            if isinstance(v, str) and k not in ("linsys_solver", "device"):
                raise ProblemError(f"settings[{k!r}]", v, "must be a number or a flag")
            _check_with_osqp(k, v)


OSQP_SETTINGS = frozenset({
    "adaptive_rho", "adaptive_rho_fraction", "adaptive_rho_interval", "adaptive_rho_tolerance",
    "alpha", "cg_max_iter", "cg_precond", "cg_tol_fraction", "cg_tol_reduction",
    "check_dualgap", "check_termination", "delta", "eps_dual_inf", "eps_prim_inf",
    "linsys_solver", "polish_refine_iter", "rho", "scaled_termination", "scaling", "sigma",
    "warm_starting", "eps_abs", "eps_rel", "max_iter", "polishing", "time_limit", "verbose"})
"""The OSQP 1.x settings ``settings`` may name."""


def _check_kind(name: str, value: Any, default: Any) -> None:
    """What OSQP's own validation lets through: a NaN or infinite number (its checks compare,
    and a NaN compares false), or a flag where OSQP holds a real number (``default``: the
    setting as OSQP stored it)."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ProblemError(f"settings[{name!r}]", value, "must be a finite number")
    if isinstance(value, bool) and isinstance(default, float):
        raise ProblemError(f"settings[{name!r}]", value, "must be a number, not a flag")


def _check_with_osqp(name: str, value: Any) -> None:
    """OSQP's own validation of one setting, on a one-variable QP: a value it refuses is a
    :class:`ProblemError` naming ``settings[name]`` with OSQP's reason (which it prints)."""
    try:
        import numpy as np
        import osqp
        import scipy.sparse as sp
    except ImportError:  # pragma: no cover - the backend is unavailable and says so
        return
    one = sp.csc_matrix(np.ones((1, 1)))
    said_py = io.StringIO()  # OSQP prints through Python's streams or C's, by build
    with tempfile.TemporaryFile(mode="w+") as sink:
        saved = [os.dup(1), os.dup(2)]
        try:
            os.dup2(sink.fileno(), 1)
            os.dup2(sink.fileno(), 2)
            with contextlib.redirect_stdout(said_py), contextlib.redirect_stderr(said_py):
                solver = osqp.OSQP()
                solver.setup(one, np.zeros(1), one, -np.ones(1), np.ones(1), verbose=False,
                             **{name: value})
            refused = None
        except Exception as e:  # OSQPException, ValueError, TypeError of a bad value
            refused = e
        finally:
            _flush_c_streams()  # OSQP's printf may sit in C's buffer of a pipe
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
        if refused is None:
            _check_kind(name, value, getattr(solver.settings, name, None))
            return
        sink.seek(0)
        said = [ln.split(":", 1)[-1].strip()
                for ln in (sink.read() + said_py.getvalue()).splitlines()
                if "validate_settings" in ln]
    first = str(refused).strip().splitlines()[0] if str(refused).strip() else ""
    reason = said[0] if said else f"is refused by OSQP ({type(refused).__name__}: {first})"
    raise ProblemError(f"settings[{name!r}]", value, reason)


def _flush_c_streams() -> None:
    """``fflush(NULL)``: C's buffered standard streams written out (a no-op where the C
    library cannot be reached)."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # pragma: no cover - no C library handle
        pass
