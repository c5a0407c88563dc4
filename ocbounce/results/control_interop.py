r"""python-control interoperability: the racket plant as a ``control.StateSpace``, solutions as
``control.TimeResponseData``, and the discrete stage weights for ``control.dlqr``.

The racket plant of Eqs 8-9 in one phase is linear and time-invariant,

.. math::
    \dot x = A x + B u,\qquad x = [r, \dot r, f]^\top,\qquad
    A = \begin{pmatrix} 0 & 1 & 0 \\ 0 & -\gamma/I & 1/I \\ 0 & 0 & -1/\tau \end{pmatrix},\quad
    B = \begin{pmatrix} 0 \\ 0 \\ 1/\tau \end{pmatrix}

(``gamma`` multiplied by ``impact_damping_factor`` in the impact phase), derived here from the
symbolic statement exactly as the grid backends derive it
(:func:`ocbounce.numerics.discretize.linear_quadratic`), so a custom plant is converted too. Every
dimension comes from the statement's matrices.

Names and units are the statement's (:attr:`~ocbounce.statement.problem.CycleProblem.signal_units`):
for the racket ``r`` in m, ``r_dot`` in m/s, ``f`` and ``u`` in N, time in s.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ocbounce._validate import option_float
from ocbounce.errors import ProblemError, UnsupportedProblem
from ocbounce.numerics.discretize import cycle_grid, linear_quadratic, zoh
from ocbounce.results.status import signal_names
from ocbounce.statement.problem import STATE_NAMES, CycleProblem
from ocbounce.statement.problem import STATE_UNITS as _RACKET_UNITS

__all__ = ["as_statespace", "to_time_response", "stage_weights", "system_name",
           "STATE_UNITS", "INPUT_UNIT"]

STATE_UNITS: Mapping[str, str] = dict(zip(STATE_NAMES, _RACKET_UNITS, strict=True))
"""Units of the racket state of Eqs 8-9 (a statement gives those of its plant:
:attr:`~ocbounce.statement.problem.CycleProblem.signal_units`)."""

INPUT_UNIT = "N"
"""Unit of the neural command ``u`` of Eq 9."""

_PHASES = ("free", "impact")


def system_name(text: str) -> str:
    """``text`` as a python-control system name: a ``.`` (which python-control reserves for
    a subsystem's signals) becomes ``_`` (``"ronsse2010 g=9.5 free"`` ->
    ``"ronsse2010 g=9_5 free"``); an empty name becomes ``"plant"``."""
    return str(text).replace(".", "_") or "plant"


def _check_phase(phase: Any) -> None:
    """Refuse a ``phase`` that is not ``"free"`` or ``"impact"``; a number (a grid step given
    where the phase belongs) is named as such."""
    if isinstance(phase, (int, float, np.number)) and not isinstance(phase, (bool, np.bool_)):
        raise ProblemError("phase", phase, "must be 'free' or 'impact', not a number",
                           f"a grid step is passed by name: dt={phase!r}")
    if not isinstance(phase, str) or phase not in _PHASES:
        raise ProblemError("phase", phase, "must be 'free' or 'impact'")


def _plant(problem: CycleProblem, phase: str) -> tuple[NDArray, NDArray]:
    """The continuous ``(A, B)`` of the physical state in ``phase`` (no affine part)."""
    if not isinstance(problem, CycleProblem):
        raise ProblemError("problem", problem, "must be a CycleProblem")
    _check_phase(phase)
    model = linear_quadratic(problem)
    n_x = problem.symbols.x.numel()
    Az, Bz = model.A[phase], model.B[phase]
    affine = Az[:n_x, n_x:]
    if np.any(affine != 0):
        raise UnsupportedProblem(
            f"the {phase}-phase plant has an affine (constant) term {affine[:, -1]}; a "
            "control.StateSpace holds only x' = A x + B u")
    return Az[:n_x, :n_x].copy(), Bz[:n_x].copy()


def as_statespace(problem: CycleProblem, phase: Literal["free", "impact"] = "free", *,
                  dt: float | None = None) -> Any:
    """The racket plant of one phase as a ``control.StateSpace``.

    Parameters
    ----------
    problem
        The statement (its plant, Eqs 8-9 by default, and parameter values).
    phase
        ``"free"`` (flight) or ``"impact"`` (ball and racket in contact: the damping times
        ``impact_damping_factor``).
    dt
        Keyword-only. None: the continuous-time system. A grid step (s): its zero-order-hold
        discretization, the matrices :func:`ocbounce.numerics.discretize.zoh` gives the grid
        backends (``expm`` of the augmented matrix), with ``sys.dt == dt``.

    Returns
    -------
    control.StateSpace
        States and outputs under the statement's names (``r, r_dot, f`` for the racket;
        ``C = I``, ``D = 0``), its inputs (``u``), named ``"<problem name> <phase>"``
        (:func:`system_name`: a ``.`` in it becomes ``_``).

    Raises
    ------
    ProblemError
        For a ``phase`` or ``dt`` that is not valid (a number given as the phase, e.g.
        ``as_statespace(problem, 0.002)``, is refused by name: the step is ``dt=0.002``).
    UnsupportedProblem
        If the plant is not linear (the message says why) or has a constant term.
    """
    import control

    A, B = _plant(problem, phase)
    n_x, n_u = B.shape
    names, inputs, _ = signal_names(problem, n_x, n_u)
    kw = dict(states=list(names), outputs=list(names), inputs=list(inputs),
              name=system_name(f"{problem.name} {phase}"))
    C, D = np.eye(n_x), np.zeros((n_x, n_u))
    if dt is None:
        return control.ss(A, B, C, D, **kw)
    h = option_float("dt", dt, positive=True)
    Ad, Bd = zoh(A, B, h)
    return control.ss(Ad, Bd, C, D, h, **kw)


def stage_weights(problem: CycleProblem, dt: float, *,
                  phase: Literal["free", "impact"] = "free",
                  cost: Literal["per_step", "exact"] = "per_step"
                  ) -> tuple[NDArray, NDArray, NDArray]:
    r"""The quadratic part of one grid step's running cost on ``(x, u)``, as ``control.dlqr``
    takes it: :math:`x^\top Q x + u^\top R u + 2 x^\top N u`.

    These are the blocks of the grid's stage weight :math:`W` on ``[x; u]`` (the target and
    the constant 1 of the augmented state dropped: they do not change the gain on ``x``), so
    the stationary gain of ``control.dlqr(as_statespace(problem, phase, dt=dt), Q, R, N)`` is
    the limit of the lqg backend's Riccati recursion (Eq 11) far from the impact. ``phase``
    and ``cost`` are keyword-only (the grid step ``dt`` is the one positional number).

    Returns
    -------
    (Q, R, N)
        ``(n_x, n_x)``, ``(n_u, n_u)`` and ``(n_x, n_u)``.
    """
    if isinstance(dt, str):
        raise ProblemError("dt", dt, "must be a grid step (s), not a name",
                           f"a phase is passed by name: phase={dt!r}")
    _check_phase(phase)
    grid = cycle_grid(problem, dt, cost=cost, include_noise=False)
    st = grid.free if phase == "free" else grid.impact
    n_x = problem.symbols.x.numel()
    n_z = st.A.shape[0]
    W = st.W
    return W[:n_x, :n_x].copy(), W[n_z:, n_z:].copy(), W[:n_x, n_z:].copy()


def to_time_response(solution: Any) -> Any:
    """A solution's trajectory as a ``control.TimeResponseData``.

    Parameters
    ----------
    solution
        A successful :class:`~ocbounce.results.solution.CycleSolution` (read by its
        attributes: ``time``, ``states``, ``sample``, ``state_names``, ...).

    Returns
    -------
    control.TimeResponseData
        ``time`` (s since the last impact), ``outputs`` and ``states`` under the statement's
        names (``r, r_dot, f`` in m, m/s, N for the racket), ``inputs`` (``u``, N) on the same
        time points: a grid backend's input is held over each step, so the value at ``t_k``
        is ``u_k`` and at the impact instant the last step's; a collocation input is sampled
        where it is defined. The units are in ``title`` and in the attribute ``units`` (a
        dict ``signal -> unit``, ``"time"`` included); ``message`` is the solver's,
        ``sysname`` the backend's.

    Raises
    ------
    ProblemError
        If ``solution`` is not a CycleSolution or carries no trajectory (a failure).
    """
    import control

    needed = ("time", "states", "sample", "success", "state_names", "input_names",
              "signal_units", "status")
    if not all(hasattr(solution, a) for a in needed):
        raise ProblemError("solution", type(solution).__name__, "must be a CycleSolution")
    t = np.asarray(solution.time, float)
    X = np.asarray(solution.states, float)
    if not solution.success or t.size < 2 or not np.all(np.isfinite(X)):
        raise ProblemError("solution", solution.status.name,
                           "carries no trajectory to convert (not a success)",
                           solution.message)
    _, u = solution.sample(t)
    U = np.atleast_2d(np.asarray(u, float))
    names, inputs = tuple(solution.state_names), tuple(solution.input_names)
    units = {"time": "s", **{n: solution.signal_units.get(n, "") for n in (*names, *inputs)}}
    title = (f"{solution.backend}: {solution.problem_name}, T* = {solution.impact_time:.6g} s "
             f"(" + ", ".join(f"{n} [{units[n]}]" for n in (*names, *inputs)) + ")")
    resp = control.TimeResponseData(
        t, X, states=X, inputs=U, output_labels=list(names), state_labels=list(names),
        input_labels=list(inputs), title=title, sysname=solution.backend,
        message=solution.message)
    resp.units = units
    return resp
