"""Results of solving one cycle: :class:`Status`, :class:`CycleSolution` and the interpolants
through which :meth:`CycleSolution.sample` reads a solution between its nodes.

Each backend supplies the interpolant of its discretization (as diffrax's solutions carry
theirs): :class:`ZOHInterpolant` for a grid (the input held over each step, the exact state of
the piecewise-linear plant between the nodes), :class:`CollocationInterpolant` for collocation
(the polynomials of each interval), :class:`LinearInterpolant` when nothing better is known.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from ocbounce.errors import OutputError
from ocbounce.numerics.discretize import one_blas_thread
from ocbounce.numerics.nlp import sample_collocation, sample_collocation_inputs
from ocbounce.results import control_interop, solution_io
from ocbounce.results.check import check_solution
from ocbounce.results.solution_io import trajectory_table
from ocbounce.results.solution_plot import plot_solution
from ocbounce.results.status import (
    CheckTolerances,
    SolutionCheck,
    Status,
    json_number,
    signal_names,
)
from ocbounce.statement.problem import CycleProblem

__all__ = ["Status", "CycleSolution", "SolutionCheck", "CheckTolerances", "Interpolant",
           "LinearInterpolant", "ZOHInterpolant", "CollocationInterpolant", "load_solution",
           "trajectory_table"]


@runtime_checkable
class Interpolant(Protocol):
    """How a solution is read between its nodes (:meth:`CycleSolution.sample` delegates here).

    An interpolant holds only what the solution's own ``time``, ``states`` and ``inputs`` do
    not (so a solution changed with :func:`dataclasses.replace` stays consistent), as arrays
    (:meth:`data`), so that a saved solution samples like the original.

    An interpolant whose input is constant over each step may say so with a class attribute
    ``held_input = True``: :meth:`CycleSolution.check` then integrates an affine plant by the
    linear map of its Runge-Kutta steps (:mod:`ocbounce.results.check`) rather than stage by
    stage (the same integrator; without the attribute, the input is sampled at every stage).
    """

    kind: ClassVar[str]

    def __call__(self, sol: CycleSolution, t: NDArray) -> tuple[NDArray, NDArray]:
        """States ``(n_x, m)`` and inputs ``(n_u, m)`` of ``sol`` at times ``t`` ``(m,)``."""
        ...

    def inputs(self, sol: CycleSolution, t: NDArray) -> NDArray:
        """The inputs alone ``(n_u, m)`` (cheaper where the states cost more)."""
        ...

    def data(self) -> dict[str, NDArray]:
        """The interpolant's own arrays (see :func:`interpolant_from_data`)."""
        ...


def _held_inputs(sol: CycleSolution, t: NDArray) -> tuple[NDArray, NDArray]:
    """The index of the step holding each ``t`` and the input held there ``(n_u, m)``."""
    U = np.asarray(sol.inputs, float)
    k = np.clip(np.searchsorted(sol.time, t, side="right") - 1, 0, U.shape[1] - 1)
    return k, U[:, k]


@dataclass(frozen=True)
class LinearInterpolant:
    """States linear between the nodes (exact at them), inputs held over each step."""

    kind: ClassVar[str] = "linear"
    held_input: ClassVar[bool] = True

    def __call__(self, sol: CycleSolution, t: NDArray) -> tuple[NDArray, NDArray]:
        X = np.asarray(sol.states, float)
        Xt = np.vstack([np.interp(t, sol.time, X[i]) for i in range(X.shape[0])])
        return Xt, _held_inputs(sol, t)[1]

    def inputs(self, sol: CycleSolution, t: NDArray) -> NDArray:
        return _held_inputs(sol, t)[1]

    def data(self) -> dict[str, NDArray]:
        return {}


@dataclass(frozen=True, eq=False)
class ZOHInterpolant:
    """A grid solution: the input held over each step and the exact state between the nodes.

    The plant is linear in each phase on the augmented state ``z = [x, c]`` (``c`` constant
    over the cycle, e.g. the impact target and 1): ``z' = A_p z + B_p u``. Between the nodes
    ``t_k`` and ``t_{k+1}`` the state is ``e^{M_p s} [z_k; u_k]`` with ``s = t - t_k`` and
    ``M_p = [[A_p, B_p], [0, 0]]``; the matrix exponential is taken once per phase and
    distinct ``s`` (rounded to 1e-12 s, the rounding corrected to first order, so the result
    is exact to double precision).

    Attributes
    ----------
    A, B
        ``(n_phases, n_z, n_z)`` and ``(n_phases, n_z, n_u)`` continuous-time matrices.
    phase
        ``(n,)``: the phase index of each of the ``n`` steps.
    constant
        ``(n_z - n_x,)``: the constant part ``c`` of the augmented state.
    """

    A: NDArray
    B: NDArray
    phase: NDArray
    constant: NDArray
    kind: ClassVar[str] = "zoh"
    held_input: ClassVar[bool] = True

    @classmethod
    def on_grid(cls, A: Mapping[str, NDArray], B: Mapping[str, NDArray], n_impact: int,
                n_steps: int, constant: NDArray) -> ZOHInterpolant:
        """The interpolant of a cycle on a grid: ``n_impact`` impact-phase steps, then
        free-phase steps (``A``, ``B``: ``phase name -> matrix``, phases ``"impact"`` and
        ``"free"``)."""
        phase = (np.arange(n_steps) >= n_impact).astype(np.int64)
        return cls(A=np.stack([np.asarray(A[p], float) for p in ("impact", "free")]),
                   B=np.stack([np.asarray(B[p], float) for p in ("impact", "free")]),
                   phase=phase, constant=np.asarray(constant, float).ravel())

    def __call__(self, sol: CycleSolution, t: NDArray) -> tuple[NDArray, NDArray]:
        time = np.asarray(sol.time, float)
        X = np.asarray(sol.states, float)
        k, U = _held_inputs(sol, t)
        out = X[:, np.clip(np.searchsorted(time, t), 0, time.size - 1)].copy()
        s = t - time[k]
        h = time[k + 1] - time[k]
        inner = (s > 0) & (s < h) & (t > time[0]) & (t < time[-1])
        if not np.any(inner):
            return out, U
        n_x, n_z, n_u = X.shape[0], self.A.shape[1], self.B.shape[2]
        idx = np.flatnonzero(inner)
        q = 1e-12
        sq = np.round(s[idx] / q)
        ph = self.phase[k[idx]]
        keys, inv = np.unique(np.stack([ph.astype(float), sq]), axis=1, return_inverse=True)
        inv = inv.ravel()
        M = np.zeros((self.A.shape[0], n_z + n_u, n_z + n_u))
        M[:, :n_z, :n_z] = self.A
        M[:, :n_z, n_z:] = self.B
        Mk = M[keys[0].astype(int)]
        from scipy.linalg import expm  # on first use: scipy.linalg costs ~0.2 s at start-up

        with one_blas_thread():  # small matrices: BLAS threads only wait (see there)
            E = expm(Mk * (keys[1] * q)[:, None, None])  # (n_keys, n_z + n_u, n_z + n_u)
        w = np.concatenate([X[:, k[idx]], np.repeat(self.constant[:, None], idx.size, 1),
                            U[:, idx]]).T  # (m, n_z + n_u)
        d = s[idx] - sq * q
        for p in np.unique(ph):  # the rounding of s, corrected to first order
            m = ph == p
            w[m] += d[m, None] * (w[m] @ M[p].T)
        z = np.empty_like(w)
        order = np.argsort(inv, kind="stable")
        cuts = np.flatnonzero(np.diff(inv[order])) + 1
        for g in np.split(order, cuts):
            z[g] = w[g] @ E[inv[g[0]]].T
        out[:, idx] = z[:, :n_x].T
        return out, U

    def inputs(self, sol: CycleSolution, t: NDArray) -> NDArray:
        return _held_inputs(sol, t)[1]

    def data(self) -> dict[str, NDArray]:
        return {"A": self.A, "B": self.B, "phase": self.phase, "constant": self.constant}


@dataclass(frozen=True, eq=False)
class CollocationInterpolant:
    """A collocation solution: on each interval, the state is the Lagrange polynomial through
    its start and its collocation points, the input the polynomial through its values there
    (:func:`ocbounce.numerics.nlp.sample_collocation`).

    Attributes
    ----------
    tau
        ``[0, tau_1 .. tau_d]`` on [0, 1].
    points
        ``(n_x, n, d)``: states at the collocation points of the ``n`` intervals.
    input_points
        ``(n, d)``: inputs at the collocation points.
    """

    tau: NDArray
    points: NDArray
    input_points: NDArray
    kind: ClassVar[str] = "lagrange"
    held_input: ClassVar[bool] = False

    def __call__(self, sol: CycleSolution, t: NDArray) -> tuple[NDArray, NDArray]:
        X, U = sample_collocation(self.tau, np.asarray(sol.time, float),
                                  np.asarray(sol.states, float), self.points, self.input_points,
                                  t)
        return X, np.atleast_2d(U)

    def inputs(self, sol: CycleSolution, t: NDArray) -> NDArray:
        return np.atleast_2d(sample_collocation_inputs(self.tau, np.asarray(sol.time, float),
                                                       self.input_points, t))

    def data(self) -> dict[str, NDArray]:
        return {"tau": self.tau, "points": self.points, "input_points": self.input_points}


INTERPOLANTS: dict[str, type] = {c.kind: c for c in (LinearInterpolant, ZOHInterpolant,
                                                      CollocationInterpolant)}
"""``kind -> class`` of the interpolants a saved solution can be read back with."""

_SAVED_INTERPOLANT = "__interpolant__"


def interpolant_from_data(kind: str, data: Mapping[str, Any]) -> Interpolant:
    """The interpolant of ``kind`` from its :meth:`~Interpolant.data`."""
    try:
        cls = INTERPOLANTS[kind]
    except KeyError:
        raise ValueError(f"unknown interpolant kind {kind!r}; known: "
                         f"{', '.join(INTERPOLANTS)}") from None
    return cls(**{k: np.asarray(v) for k, v in data.items()})



@dataclass(frozen=True)
class CycleSolution:
    """The solution of one cycle by one backend.

    Array shapes follow python-control: ``time`` is ``(n_t,)``, ``states`` is ``(n_x, n_t)``
    (in the order of :attr:`state_names`: ``r``, ``r_dot``, ``f`` for the racket of Eqs 8-9),
    ``inputs`` is ``(n_u, n_t - 1)`` (the input held over each step, or
    sampled at the step start for continuous-input backends).

    Attributes
    ----------
    backend
        Name of the backend that produced it.
    status, message
        Outcome and the backend's explanation.
    impact_time
        ``T*``, the planned impact time after the last impact (s).
    cost
        Optimal cost (the expected cost when the backend models noise).
    cost_terms
        The cost by term name; sums to ``cost``.
    time, states, inputs
        The (nominal) optimal trajectory.
    setup_time, solve_time
        Wall-clock seconds spent transcribing and solving.
    extras
        Backend-specific results (gains, duals, warm-start data, ...) that no other module
        reads: what a consumer reads is a typed attribute.
    problem_name
        Label of the problem solved.
    dt
        Grid step (s) of a grid backend; ``None`` for a continuous-time method.
    grid_only
        True when T* can only be a grid time (no sub-grid refinement).
    refined
        True when T* was refined below the grid.
    grid_impact_time
        The best impact time on the grid (s), for grid backends.
    target
        ``[r_des, r_dot_des]`` the solution steers to (Eq 6 at T*).
    landscape
        ``(impact_times, costs)``: the cost of each impact time the backend evaluated.
    on_bound
        T* lies on a bound of the searched range.
    impact_time_range
        The range of impact times searched (s).
    iterations
        Solver iterations (``None`` for a direct method).
    nodes
        Times (s) at which the backend enforces path constraints, besides ``time``.
    residuals
        The :class:`SolutionCheck` computed when the backend returned it.
    interpolant
        How :meth:`sample` reads the solution between its nodes (supplied by the backend;
        ``None``: :class:`LinearInterpolant`).
    problem
        The problem solved (not serialized; lets :meth:`check` run without arguments).
    state_names, input_names, signal_units
        The statement's names of the states and inputs and ``name -> unit`` of each (taken
        from :attr:`problem` when it is given; saved with the solution; without a problem,
        ``r, r_dot, f`` for three states and ``x0, x1, ...`` otherwise, see
        :func:`~ocbounce.results.status.signal_names`). Every output (:meth:`to_dataframe`,
        :meth:`to_xarray`, :meth:`plot`, :meth:`to_time_response`) is written in them.
    """

    backend: str
    status: Status
    message: str
    impact_time: float
    cost: float
    cost_terms: Mapping[str, float]
    time: NDArray
    states: NDArray
    inputs: NDArray
    setup_time: float = 0.0
    solve_time: float = 0.0
    extras: Mapping[str, Any] = field(default_factory=dict)
    problem_name: str = ""
    dt: float | None = None
    grid_only: bool = False
    refined: bool = False
    grid_impact_time: float = float("nan")
    target: NDArray | None = None
    landscape: tuple[NDArray, NDArray] | None = None
    on_bound: bool = False
    impact_time_range: tuple[float, float] | None = None
    iterations: int | None = None
    nodes: NDArray | None = None
    residuals: SolutionCheck | None = None
    interpolant: Interpolant | None = field(default=None, repr=False, compare=False)
    problem: CycleProblem | None = field(default=None, repr=False, compare=False)
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    signal_units: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.problem is None and self.state_names:
            return
        n_x = int(np.shape(self.states)[0]) if np.ndim(self.states) == 2 else 0
        n_u = int(np.shape(self.inputs)[0]) if np.ndim(self.inputs) == 2 else 1
        states, inputs, units = signal_names(self.problem, n_x, n_u)
        object.__setattr__(self, "state_names", states)
        object.__setattr__(self, "input_names", inputs)
        object.__setattr__(self, "signal_units", units)

    @property
    def success(self) -> bool:
        """True when :attr:`status` is ``OPTIMAL`` or ``INACCURATE``."""
        return self.status.success

    @classmethod
    def failure(cls, backend: str, problem: Any, status: Status, message: str,
                setup_time: float = 0.0, solve_time: float = 0.0,
                extras: Mapping[str, Any] | None = None, **fields: Any) -> CycleSolution:
        """A solution that carries no answer: NaN impact time and cost, empty trajectory, and
        the reason in ``message`` (never a silent number). ``fields`` sets typed fields such
        as ``landscape`` (what was evaluated before the failure)."""
        nan = float("nan")
        return cls(backend=backend, status=status, message=message, impact_time=nan,
                   cost=nan, cost_terms={t.name: nan for t in problem.cost_terms},
                   time=np.zeros(0), states=np.zeros((problem.n_x, 0)),
                   inputs=np.zeros((problem.symbols.n_u, 0)),
                   setup_time=setup_time, solve_time=solve_time, extras=dict(extras or {}),
                   problem_name=problem.name, problem=problem, **fields)

    def check(self, problem: CycleProblem | None = None,
              tolerances: CheckTolerances | None = None) -> SolutionCheck:
        """Recompute the residuals of this solution from its own trajectory.

        The plant is integrated over every sample interval from the interval's start with the
        solution's own input (:meth:`sample`) and compared with the state at its end; every
        constraint is evaluated at every node in its window, the start and the impact instant
        included; the reported target is compared with Eq 6 at T*.

        Parameters
        ----------
        problem
            The problem solved (default: the one the backend recorded).
        tolerances
            Default: those the backend states for its solutions.
        """
        prob = problem if problem is not None else self.problem
        if prob is None:
            raise ValueError("this solution records no problem: pass check(problem)")
        tol = tolerances or (self.residuals.tolerances if self.residuals else CheckTolerances())
        return check_solution(prob, self, tol)

    @property
    def impact_state(self) -> NDArray:
        """The plant state at the planned impact (``[r, r_dot, f]`` for the racket)."""
        return np.asarray(self.states)[:, -1]

    def sample(self, t: Any) -> tuple[NDArray, NDArray]:
        """States and inputs at times ``t`` (s since the cycle start), read through the
        backend's :attr:`interpolant` (the grid's held input and exact state between the
        nodes, collocation's polynomials, ...; linear states and held inputs when the backend
        supplied none).

        Returns
        -------
        (states, inputs)
            ``(n_x, n)``, and ``(n,)`` for one input (``(n_u, n)`` for several).
        """
        t = np.atleast_1d(np.asarray(t, dtype=float))
        fn = self.interpolant if self.interpolant is not None else LinearInterpolant()
        X, U = fn(self, t)
        return np.asarray(X), _squeeze(U)

    def sample_inputs(self, t: Any) -> NDArray:
        """The inputs of :meth:`sample` alone (without the states' cost)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        fn = self.interpolant if self.interpolant is not None else LinearInterpolant()
        return _squeeze(fn.inputs(self, t))

    def summary(self) -> dict[str, Any]:
        """A JSON-serializable summary (the ``--json`` output of the CLI)."""
        return {
            "backend": self.backend,
            "status": self.status.name.lower(),
            "success": self.success,
            "message": self.message,
            "impact_time": json_number(self.impact_time),
            "cost": json_number(self.cost),
            "cost_terms": {k: json_number(v) for k, v in self.cost_terms.items()},
            "setup_time": self.setup_time,
            "solve_time": self.solve_time,
            "problem": self.problem_name,
            "residuals": self.residuals.summary() if self.residuals is not None else None,
        }

    def to_json(self, **kw: Any) -> str:
        """:meth:`summary` as a JSON string."""
        return json.dumps(self.summary(), **kw)

    def to_dataframe(self):
        """The trajectory as a :class:`pandas.DataFrame`: ``time``, then every state and input
        under the statement's names (an input is NaN at the last sample); see
        :func:`trajectory_table`."""
        return solution_io.trajectory_table(self)

    def save(self, path: Any) -> Any:
        """Save to one ``.npz`` file (trajectory, landscape, gains, extras, residuals, the
        signals' names and units and metadata; not the problem statement). Returns the path.
        See :mod:`ocbounce.results.solution_io`."""
        sol = self
        if self.interpolant is not None:  # carried through the file's generic arrays
            saved = {"kind": self.interpolant.kind, **self.interpolant.data()}
            sol = dataclasses.replace(self, extras={**self.extras, _SAVED_INTERPOLANT: saved})
        return solution_io.save_solution(sol, path)

    @classmethod
    def load(cls, path: Any, *, verify: bool = True) -> CycleSolution:
        """A solution saved by :meth:`save` (equal to it field by field, without the
        problem).

        Parameters
        ----------
        path
            The ``.npz`` file.
        verify
            Check the SHA-256 the file records of its metadata and of every array (a file
            written before they were recorded needs ``verify=False``). Shapes, dtypes, types
            and the status are checked either way.

        Raises
        ------
        OutputError
            The file is not a saved solution, is damaged or changed since it was written, or
            holds fields a solution cannot have (the message names the file and the array or
            field, and how to bypass the hash check).
        """
        kw = solution_io.load_solution_fields(path, verify=verify)
        extras = dict(kw.get("extras") or {})
        saved = extras.pop(_SAVED_INTERPOLANT, None)
        if saved is not None:
            kw.update(extras=extras, interpolant=_saved_interpolant(saved, kw, path))
        return cls(**kw)

    def to_time_response(self) -> Any:
        """The trajectory as a ``control.TimeResponseData`` (python-control), with names and
        units; see :func:`ocbounce.results.control_interop.to_time_response`."""
        return control_interop.to_time_response(self)

    def to_xarray(self):
        """The trajectory, Q(T) landscape and gains as an :class:`xarray.Dataset` with units
        (every state and input under the statement's name)."""
        return solution_io.solution_to_xarray(self)

    def plot(self, path: Any = None, *, fig: Any = None, axes: Any = None,
             landscape: bool = True):
        """Every state and input over the cycle (``r, r_dot, f, u`` for the racket) and the
        Q(T) landscape, in a grid three panels wide, units on every axis; draws into ``axes``
        (one per signal, then the landscape) or lays out in ``fig`` when given, saves to
        ``path`` when given, and returns the figure (see
        :func:`ocbounce.results.solution_plot.plot_solution`)."""
        return plot_solution(self, path, fig=fig, axes=axes, landscape=landscape)

    def __repr__(self) -> str:
        grid = f", dt={self.dt:g} s" if self.dt is not None else ""
        return (f"CycleSolution({self.backend!r}, {self.status.name}: T*={self.impact_time:.6g}"
                f" s, cost={self.cost:.6g}, {len(self.time)} nodes{grid})")


def _squeeze(U: Any) -> NDArray:
    """``(n,)`` for one input, ``(n_u, n)`` for several."""
    U = np.asarray(U)
    return U[0] if U.ndim == 2 and U.shape[0] == 1 else U




def _saved_interpolant(saved: Any, kw: Mapping[str, Any], path: Any) -> Interpolant:
    """The interpolant a file carries, its arrays checked against the trajectory's shapes."""
    try:
        data = dict(saved)
        kind = data.pop("kind")
        if not all(isinstance(v, np.ndarray) and v.dtype.kind in "iuf" for v in data.values()):
            raise ValueError("its data must be real arrays")
        fn = interpolant_from_data(kind, data)
        if isinstance(fn, ZOHInterpolant):
            n_x, n_steps = kw["states"].shape[0], kw["inputs"].shape[1]
            n_p, n_z = fn.A.shape[0], fn.A.shape[1]
            if fn.A.shape != (n_p, n_z, n_z) or fn.B.shape[:2] != (n_p, n_z) or \
                    fn.B.shape[2] != kw["inputs"].shape[0] or fn.phase.shape != (n_steps,) or \
                    fn.constant.shape != (n_z - n_x,) or fn.phase.dtype.kind not in "iu" or \
                    (n_steps and not 0 <= fn.phase.min() <= fn.phase.max() < n_p):
                raise ValueError("its arrays do not match the trajectory's shapes")
    except (ValueError, TypeError, KeyError, IndexError, AttributeError) as e:
        raise OutputError(f"{path} does not hold a valid solution: its interpolant cannot be "
                          f"rebuilt ({e}); the file is damaged or was not written by "
                          "CycleSolution.save") from None
    return fn


def load_solution(path: Any, *, verify: bool = True) -> CycleSolution:
    """A solution saved by :meth:`CycleSolution.save` (:meth:`CycleSolution.load`)."""
    return CycleSolution.load(path, verify=verify)

