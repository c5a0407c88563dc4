"""The symbols a cycle's statement is written in (:class:`Symbols`), the names of the racket
state of Eqs 8-9 and of the impact target of Eq 6, and the checks of names and expressions the
pieces of a statement share."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import casadi as ca
import numpy as np

from ocbounce.errors import ProblemError
from ocbounce.statement import ball as ballmod

__all__ = ["STATE_NAMES", "STATE_UNITS", "TARGET_NAMES", "Symbols"]

STATE_NAMES: tuple[str, ...] = ("r", "r_dot", "f")
"""Racket state: position (m), velocity (m/s), muscle force (N) — Eqs 8-9."""

STATE_UNITS: tuple[str, ...] = ("m", "m/s", "N")
"""Units of the racket state :data:`STATE_NAMES`."""

TARGET_NAMES: tuple[str, ...] = ("r_des", "r_dot_des")
"""Impact target: racket position and velocity to reach at the next impact (Eq 6)."""

class NoSuchName(ProblemError, KeyError):
    """A name (symbol, cost term) that the problem does not have; also a ``KeyError``."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


def checked_name(what: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise ProblemError(what, value, "must be a non-empty string")
    return value


def checked_names(what: str, names: Iterable[str]) -> tuple[str, ...]:
    """A non-empty tuple of distinct identifiers."""
    if isinstance(names, str) or not isinstance(names, Iterable):
        raise ProblemError(what, names, "must be a sequence of names")
    out = tuple(names)
    if not out or not all(isinstance(n, str) and n.isidentifier() for n in out):
        raise ProblemError(what, out, "must be a non-empty sequence of identifiers")
    if len(set(out)) != len(out):
        raise ProblemError(what, out, "must be distinct")
    return out


def checked_units(what: str, units: Iterable[str], states: tuple[str, ...] | None = None
           ) -> tuple[str, ...]:
    """A tuple of unit strings; for ``states``, one per state (``()``: the racket's units for
    the racket's states, no unit otherwise)."""
    if isinstance(units, str) or not isinstance(units, Iterable):
        raise ProblemError(what, units, "must be a sequence of unit strings")
    out = tuple(units)
    if not all(isinstance(u, str) for u in out):
        raise ProblemError(what, out, "must be a sequence of unit strings")
    if states is None:
        return out
    if not out:
        racket = dict(zip(STATE_NAMES, STATE_UNITS, strict=True))
        return tuple(racket.get(n, "") for n in states)
    if len(out) != len(states):
        raise ProblemError(what, out, f"must give one unit per state ({len(states)})")
    return out


def check_symbols(sym: Any) -> None:
    if not isinstance(sym, Symbols):
        raise ProblemError("sym", sym, "must be the problem's Symbols (problem.symbols)")


def scalar_expr(what: str, expr: Any) -> ca.SX:
    """``expr`` as a scalar CasADi SX expression (a number is a constant expression)."""
    if isinstance(expr, (bool, np.bool_, str, bytes)) or expr is None:
        raise ProblemError(what, expr, "must be a scalar CasADi expression")
    try:
        out = ca.SX(expr)
    except (TypeError, ValueError, NotImplementedError, RuntimeError):
        raise ProblemError(what, expr, "must be a scalar CasADi expression") from None
    if out.shape != (1, 1):
        raise ProblemError(what, out.shape, "must be a scalar expression (1x1)")
    return out


class Symbols:
    """The CasADi symbols a problem statement is written in.

    Parameters
    ----------
    parameter_names
        Names of the parameters (each becomes a scalar symbol).
    states
        Names of the plant's states, in order (default the racket of Eqs 8-9, ``r, r_dot, f``).
    inputs
        Names of the inputs (default ``u``, the neural command of Eq 9).
    targets
        Names of the impact target's entries (default ``r_des, r_dot_des``, Eq 6).

    Attributes
    ----------
    x
        State (``n_x`` x 1 SX), entries named :attr:`state_names`.
    u
        Control input (``n_u`` x 1 SX).
    t
        Time since the start of the cycle (the last impact), s.
    T
        Free impact time (cycle duration), s.
    target
        The impact target (``n_target`` x 1 SX), entries named :attr:`target_names`.
    p
        Column of every parameter symbol, in :attr:`names` order.
    names
        Parameter names.
    """

    def __init__(self, parameter_names: Iterable[str], states: Iterable[str] = STATE_NAMES,
                 inputs: Iterable[str] = ("u",), targets: Iterable[str] = TARGET_NAMES):
        self.state_names = checked_names("states", states)
        self.input_names = checked_names("inputs", inputs)
        self.target_names = checked_names("targets", targets)
        taken = [*self.state_names, *self.input_names, *self.target_names, "t", "T"]
        if len(set(taken)) != len(taken):
            raise ProblemError("states, inputs and targets", taken,
                               "must have distinct names (and not t or T)")
        self.x = ca.SX.sym("x", len(self.state_names))
        self.u = ca.SX.sym("u", len(self.input_names))
        self.t = ca.SX.sym("t")
        self.T = ca.SX.sym("T")
        self.target = ca.SX.sym("target", len(self.target_names))
        self.names: tuple[str, ...] = tuple(dict.fromkeys(parameter_names))
        clash = sorted(set(self.names) & set(taken))
        if clash:
            raise ProblemError("parameter names", clash,
                               "must differ from the state, input and target names")
        self._p = {n: ca.SX.sym(n) for n in self.names}
        self.p = ca.vertcat(*self._p.values()) if self._p else ca.SX(0, 1)

    @property
    def n_x(self) -> int:
        """Number of states."""
        return len(self.state_names)

    @property
    def n_u(self) -> int:
        """Number of inputs."""
        return len(self.input_names)

    @property
    def n_target(self) -> int:
        """Number of entries of the impact target."""
        return len(self.target_names)

    def extended(self, names: Iterable[str]) -> Symbols:
        """A copy that also holds ``names`` as parameters (existing symbols are shared)."""
        new = object.__new__(Symbols)
        new.__dict__.update({k: v for k, v in self.__dict__.items() if k not in ("_p", "p")})
        new._p = dict(self._p)
        for n in names:
            if n not in new._p:
                new._p[n] = ca.SX.sym(n)
        new.names = tuple(new._p)
        new.p = ca.vertcat(*new._p.values())
        return new

    def state(self, name: str) -> ca.SX:
        """The state called ``name``."""
        return self.x[self.state_index(name)]

    def state_index(self, name: str) -> int:
        """Position of the state called ``name`` in :attr:`x`."""
        if name not in self.state_names:
            raise NoSuchName("state", name, "names no state of the problem",
                              f"states: {', '.join(self.state_names)}")
        return self.state_names.index(name)

    def target_entry(self, name: str) -> ca.SX:
        """The target entry called ``name``."""
        if name not in self.target_names:
            raise NoSuchName("target", name, "names no target entry of the problem",
                              f"targets: {', '.join(self.target_names)}")
        return self.target[self.target_names.index(name)]

    # convenient names from the paper: the racket's states (Eqs 8-9) and the target (Eq 6)
    r = property(lambda self: self.state("r"), doc="The racket position r (Eq 8).")
    r_dot = property(lambda self: self.state("r_dot"), doc="The racket velocity (Eq 8).")
    f = property(lambda self: self.state("f"), doc="The racket force f (Eq 9).")
    r_des = property(lambda self: self.target_entry("r_des"),
                     doc="The desired racket position at impact (Eq 6).")
    r_dot_des = property(lambda self: self.target_entry("r_dot_des"),
                         doc="The desired racket velocity at impact (Eq 6).")

    def __getitem__(self, name: str) -> ca.SX:
        if name in self._p:
            return self._p[name]
        if name in self.state_names:
            return self.state(name)
        if name in self.input_names:
            return self.u[self.input_names.index(name)]
        if name in self.target_names:
            return self.target_entry(name)
        if name in ("t", "T"):
            return getattr(self, name)
        raise NoSuchName("symbol", name,
                          "names no symbol of the problem",
                          f"states and inputs: {', '.join(self.state_names + self.input_names)}"
                          f"; parameters: {', '.join(self.names)}")

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in self._p

    def ball(self) -> tuple[ca.SX, ca.SX]:
        """Ball position and velocity at time ``t`` of the cycle (Eq 1), symbolically."""
        return ballmod.flight(self.t, self["ball_position"], self["ball_velocity"],
                              self["gravity"])
