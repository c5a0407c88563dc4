r"""Ball flight, the impact law and the passive stability of the ball-racket map.

Every function names the equation of Ronsse, Wei & Sternad (2010) that it implements. Heights
are in metres (upwards), velocities in m/s, gravity ``g`` is the magnitude in m/s^2 (> 0), and
``restitution`` is the coefficient :math:`\alpha` of Eq 3.

The closed forms accept floats, NumPy arrays, or CasADi expressions (the symbolic cycle problem
uses the same functions, so each equation lives in exactly one place). Numeric inputs are
validated; symbolic ones are not.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce import _validate as V
from ocbounce.errors import ProblemError

__all__ = [
    "flight",
    "apex",
    "apex_time",
    "impact",
    "period_from_velocity",
    "steady_period",
    "steady_drop",
    "desired_racket_velocity",
    "impact_target",
    "vhe_gain_optimal",
    "time_at_height",
    "impact_map",
    "impact_map_jacobian",
    "PeriodOneFixedPoint",
    "period_one_fixed_point",
    "passive_stability_bounds",
]


def _sqrt(x: Any) -> Any:
    if V.is_symbolic(x):
        import casadi as ca

        return ca.sqrt(x)
    return np.sqrt(x)


_UNSET: Any = object()


_PLAIN = (float, int)
_QUIET = contextlib.nullcontext()


def _quiet(*values: Any) -> Any:
    """Silence NumPy's overflow warnings (overflows are reported by :func:`_done`); Python
    scalars do not warn, so they skip the cost of the context."""
    if all(type(v) in _PLAIN for v in values):
        return _QUIET
    return np.errstate(all="ignore")


def _check(g: Any = _UNSET, restitution: Any = _UNSET, **finite: Any) -> bool:
    """Validate numeric inputs by the caller's parameter names; False if any is symbolic
    (a CasADi expression: nothing is checked, nothing needs to be). A number or a NumPy array
    is accepted; a list or tuple is not (the arithmetic of Eq 1-6 is not defined on it)."""
    given = {"g": g, "restitution": restitution, **finite}
    given = {k: v for k, v in given.items() if v is not _UNSET}
    if all(type(v) in _PLAIN for v in given.values()):  # the fast path: Python scalars
        if g is not _UNSET:
            V.gravity(g, "g")
        if restitution is not _UNSET:
            V.restitution(restitution)
        for name, value in finite.items():
            if not math.isfinite(value):
                raise ProblemError(name, value, "must be a finite number")
        return True
    if V.is_symbolic(*given.values()):
        return False
    for name, value in given.items():
        if isinstance(value, (list, tuple)):
            raise ProblemError(name, value, "must be a number or a NumPy array, not a "
                               f"{type(value).__name__}")
    if g is not _UNSET:
        V.gravity(g, "g")
    if restitution is not _UNSET:
        V.restitution(restitution)
    for name, value in finite.items():
        V.finite(name, value)
    return True


def _scalars(g: Any = _UNSET, restitution: Any = _UNSET, **values: Any) -> dict[str, float]:
    """Validate scalar-only inputs and return them as floats, by name."""
    out = {name: V.real(name, v) for name, v in values.items()}
    if g is not _UNSET:
        out["g"] = V.real("g", g)
        V.gravity(out["g"], "g")
    if restitution is not _UNSET:
        out["restitution"] = V.real("restitution", restitution)
        V.restitution(out["restitution"])
    return out


def _done(result: Any, **inputs: Any) -> Any:
    """``result`` if every number in it is finite, else a ProblemError naming the input of
    extreme magnitude that made it overflow."""
    return V.finite_result(result, inputs)


def flight(t: Any, position: Any, velocity: Any, g: Any) -> tuple[Any, Any]:
    r"""Ballistic flight between impacts (Eq 1).

    .. math:: b(t) = b_k + \dot b_k t - \tfrac12 g t^2,\qquad \dot b(t) = \dot b_k - g t

    Parameters
    ----------
    t
        Time since the impact (s).
    position, velocity
        Ball position ``b_k`` (m) and velocity ``\dot b_k`` (m/s) just after the impact.
    g
        Gravity (m/s^2, > 0).

    Returns
    -------
    (b, b_dot)
        Ball position and velocity at ``t``.
    """
    if not _check(g=g, t=t, position=position, velocity=velocity):
        return _flight(t, position, velocity, g)
    with _quiet(t, position, velocity, g):
        out = _flight(t, position, velocity, g)
    return _done(out, t=t, position=position, velocity=velocity, g=g)


def _flight(t: Any, position: Any, velocity: Any, g: Any) -> tuple[Any, Any]:
    return position + velocity * t - 0.5 * g * t * t, velocity - g * t


def apex_time(velocity: Any, g: Any) -> Any:
    r"""Time from the impact to the apex, :math:`t_{apex} = \dot b_k / g` (text after Eq 1)."""
    if not _check(g=g, velocity=velocity):
        return velocity / g
    with _quiet(velocity, g):
        return _done(velocity / g, velocity=velocity, g=g)


def apex(position: Any, velocity: Any, g: Any) -> Any:
    r"""Apex height of the flight that follows an impact (Eq 2).

    .. math:: b_{apex,k} = b_k + \dot b_k^2 / (2g)

    Valid for an upward velocity ``velocity >= 0``; for a ball already falling the highest point
    of the remaining flight is ``position`` itself, which this formula does not return.
    """
    if not _check(g=g, position=position, velocity=velocity):
        return position + velocity * velocity / (2.0 * g)
    with _quiet(position, velocity, g):
        out = position + velocity * velocity / (2.0 * g)
    return _done(out, position=position, velocity=velocity, g=g)


def impact(velocity_before: Any, racket_velocity: Any, restitution: Any) -> Any:
    r"""The impact law (Eq 3): ball velocity just after an impact.

    .. math:: \dot b_k = -\alpha \dot b_k^- + (1+\alpha) \dot r_k

    Parameters
    ----------
    velocity_before
        Ball velocity just before the impact, :math:`\dot b_k^-` (m/s, negative when falling).
    racket_velocity
        Racket velocity at the impact, :math:`\dot r_k` (m/s).
    restitution
        Coefficient of restitution :math:`\alpha \in [0, 1]`.
    """
    if not _check(restitution=restitution, velocity_before=velocity_before,
                  racket_velocity=racket_velocity):
        return -restitution * velocity_before + (1.0 + restitution) * racket_velocity
    with _quiet(velocity_before, racket_velocity, restitution):
        out = -restitution * velocity_before + (1.0 + restitution) * racket_velocity
    return _done(out, velocity_before=velocity_before, racket_velocity=racket_velocity)


def period_from_velocity(velocity: Any, g: Any) -> Any:
    r"""Steady-state impact-to-impact period from the ball's release velocity (Eq 4).

    .. math:: T = 2 \dot b^* / g
    """
    if not _check(g=g, velocity=velocity):
        return 2.0 * velocity / g
    with _quiet(velocity, g):
        return _done(2.0 * velocity / g, velocity=velocity, g=g)


def steady_period(g: Any, drop: Any) -> Any:
    r"""Steady-state period for an apex-to-impact drop :math:`\Delta b` (Eq 5).

    .. math:: T = \sqrt{\tfrac{8}{g}\,(b^*_{apex} - b^*)}

    Parameters
    ----------
    g
        Gravity (m/s^2, > 0).
    drop
        :math:`b^*_{apex} - b^*` (m, > 0).
    """
    if not _check(g=g, drop=drop):
        return _sqrt(8.0 * drop / g)
    V.positive("drop", drop)
    with _quiet(drop, g):
        return _done(_sqrt(8.0 * drop / g), drop=drop, g=g)


def steady_drop(g: Any, period: Any) -> Any:
    r"""Apex-to-impact drop implied by a steady period: Eq 5 solved for :math:`\Delta b`."""
    if not _check(g=g, period=period):
        return g * period * period / 8.0
    with _quiet(period, g):
        return _done(g * period * period / 8.0, period=period, g=g)


def desired_racket_velocity(
    position: Any, velocity_before: Any, g: Any, restitution: Any, target_apex: Any
) -> Any:
    r"""Racket velocity at impact that sends the ball to the target apex (Eq 6).

    .. math::
        \dot r_{des,k} = \frac{\alpha \dot b_k^- + \sqrt{2 g (b^*_{apex} - b_k)}}{1 + \alpha}

    Parameters
    ----------
    position
        Ball (= racket) position at the impact, :math:`b_k` (m); must not exceed ``target_apex``.
    velocity_before
        Ball velocity just before the impact, :math:`\dot b_k^-` (m/s).
    g, restitution, target_apex
        Gravity, coefficient of restitution, target apex height :math:`b^*_{apex}` (m).
    """
    if not _check(g=g, restitution=restitution, position=position,
                  velocity_before=velocity_before, target_apex=target_apex):
        return _eq6(position, velocity_before, g, restitution, target_apex)
    if np.any(np.asarray(position, dtype=float) > np.asarray(target_apex, dtype=float)):
        raise ProblemError(
            "target_apex", target_apex,
            f"must be at or above the impact position {position!r}",
            "the ball cannot be sent up to a target below the impact (Eq 6)",
        )
    with _quiet(position, velocity_before, g, restitution, target_apex):
        out = _eq6(position, velocity_before, g, restitution, target_apex)
    return _done(out, position=position, velocity_before=velocity_before, g=g,
                 target_apex=target_apex)


def _eq6(position: Any, velocity_before: Any, g: Any, restitution: Any,
         target_apex: Any) -> Any:
    return (restitution * velocity_before + _sqrt(2.0 * g * (target_apex - position))) / (
        1.0 + restitution
    )


def impact_target(T: Any, position: Any, velocity: Any, g: Any, restitution: Any,
                  target_apex: Any) -> tuple[Any, Any]:
    r"""The racket state to reach at an impact ``T`` after the last one (Eqs 1 and 6).

    .. math::
        r_{des}(T) = b(T),\qquad
        \dot r_{des}(T) = \frac{\alpha\dot b^-(T) + \sqrt{2g(b^*_{apex} - b(T))}}{1+\alpha}

    Parameters
    ----------
    T
        Impact time(s) after the last impact (s).
    position, velocity
        Ball state just after the last impact.
    g, restitution, target_apex
        Gravity, coefficient of restitution, target apex height.

    Returns
    -------
    (r_des, r_dot_des)
    """
    if not _check(g=g, restitution=restitution, T=T, position=position, velocity=velocity,
                  target_apex=target_apex):
        b, b_dot = _flight(T, position, velocity, g)
        return b, _eq6(b, b_dot, g, restitution, target_apex)
    with _quiet(T, position, velocity, g):
        b, b_dot = _flight(T, position, velocity, g)
    _done((b, b_dot), T=T, position=position, velocity=velocity, g=g)
    apex_ = np.asarray(target_apex, dtype=float)
    if np.any(np.asarray(b) > apex_ + 1e-9 * (1.0 + np.abs(apex_))):
        raise ProblemError("T", T, f"gives an impact above target_apex={target_apex!r} "
                           f"(ball flight from position={position!r}, velocity={velocity!r})",
                           "use the admissible impact times (descending branch)")
    b_eq6 = np.minimum(b, apex_)  # round-off at the admissible bound
    with _quiet(T, position, velocity, g, restitution, target_apex):
        r_dot = _eq6(b_eq6, b_dot, g, restitution, target_apex)
    return b, _done(r_dot, T=T, position=position, velocity=velocity, g=g,
                    target_apex=target_apex)


def vhe_gain_optimal(g: Any, restitution: Any, drop: Any) -> Any:
    r"""Optimal velocity-height (V/HE) gain that cancels a height error in one impact (Eq 13).

    .. math:: V/HE_{optimal} = \frac{-\alpha}{2(1+\alpha)} \sqrt{\frac{2g}{\Delta b}}

    Parameters
    ----------
    g, restitution
        Gravity and coefficient of restitution.
    drop
        :math:`\Delta b`, distance between the target apex and the mean impact position (m).

    Returns
    -------
    float
        d(racket velocity at impact k+1) / d(HE in cycle k), in (m/s)/m = 1/s.
    """
    if not _check(g=g, restitution=restitution, drop=drop):
        return -restitution / (2.0 * (1.0 + restitution)) * _sqrt(2.0 * g / drop)
    V.positive("drop", drop)
    with _quiet(g, restitution, drop):
        out = -restitution / (2.0 * (1.0 + restitution)) * _sqrt(2.0 * g / drop)
    return _done(out, drop=drop, g=g)


def time_at_height(
    position: float, velocity: float, g: float, height: float, branch: str = "descending"
) -> float:
    """Time after the impact at which the ball of Eq 1 passes ``height``.

    Parameters
    ----------
    position, velocity
        Ball state just after the impact.
    g
        Gravity.
    height
        Height to reach (m).
    branch
        ``"descending"`` (the later root) or ``"ascending"`` (the earlier root).

    Returns
    -------
    float
        The time (s), or ``nan`` if the flight never reaches ``height`` on that branch
        (for ``"ascending"``, also when the root lies in the past).
    """
    x = _scalars(g=g, position=position, velocity=velocity, height=height)
    position, velocity, g, height = x["position"], x["velocity"], x["g"], x["height"]
    if not isinstance(branch, str) or branch not in ("descending", "ascending"):
        raise ProblemError("branch", branch, "must be 'descending' or 'ascending'")
    disc = velocity * velocity + 2.0 * g * (position - height)
    if not math.isfinite(disc):
        _done(disc, **x)
    if disc < 0:
        return float("nan")
    root = math.sqrt(disc)
    t = (velocity + root) / g if branch == "descending" else (velocity - root) / g
    if not math.isfinite(t):
        _done(t, **x)
    return float(t) if t >= 0 else float("nan")


# --------------------------------------------------------------------------------------------
# Passive dynamic stability of the period-1 ball-racket impact map
# --------------------------------------------------------------------------------------------


def impact_map(
    phase: float,
    velocity: float,
    *,
    period: float,
    racket_velocity: float,
    racket_acceleration: float,
    g: float,
    restitution: float,
) -> tuple[float, float]:
    r"""One step of the ball-racket impact map with a periodic racket (Eqs 1 and 3).

    The racket repeats with ``period`` and is described near its impact phase by its local
    Taylor expansion :math:`r(kT+\delta) = \dot r^*\delta + \tfrac12 \ddot r^*\delta^2`
    (the position offset is irrelevant to the map). The state of the map is the impact's phase
    offset :math:`\delta_k = t_k - kT` and the ball velocity just after it, :math:`v_k`. The next
    impact solves :math:`r(\delta_k) + v_k\tau - \tfrac12 g\tau^2 = r(\delta_{k+1})` with
    :math:`\tau = T + \delta_{k+1} - \delta_k` (Eq 1), and Eq 3 gives
    :math:`v_{k+1} = -\alpha(v_k - g\tau) + (1+\alpha)\dot r(\delta_{k+1})`.

    Returns
    -------
    (phase, velocity)
        :math:`(\delta_{k+1}, v_{k+1})`.
    """
    x = _scalars(g=g, restitution=restitution, phase=phase, velocity=velocity,
                 period=period, racket_velocity=racket_velocity,
                 racket_acceleration=racket_acceleration)
    V.positive("period", x["period"])
    g, restitution, phase, velocity = x["g"], x["restitution"], x["phase"], x["velocity"]
    T, rv, ra = x["period"], x["racket_velocity"], x["racket_acceleration"]

    def r(d: float) -> float:
        return rv * d + 0.5 * ra * d * d

    # quadratic in s = delta_{k+1}:  r(dk) + v (T + s - dk) - g/2 (T + s - dk)^2 - r(s) = 0
    h = T - phase
    a2 = -0.5 * g - 0.5 * ra
    a1 = velocity - g * h - rv
    a0 = r(phase) + velocity * h - 0.5 * g * h * h
    _done((a2, a1, a0), **x)
    if abs(a2) < 1e-300:  # degenerate (g = -racket acceleration): the map is linear
        if a1 == 0:
            raise ProblemError("racket_acceleration", ra,
                               "makes the impact map degenerate (equal to -g with no "
                               "relative velocity)")
        roots = np.array([-a0 / a1])
    else:
        roots = np.roots([a2, a1, a0])
    roots = roots[np.isreal(roots)].real
    roots = roots[T + roots - phase > 0]
    if roots.size == 0:
        raise ProblemError("velocity", velocity,
                           f"the ball never returns to the racket (phase={phase!r}, "
                           f"period={T!r}, g={g!r}, racket_velocity={rv!r}, "
                           f"racket_acceleration={ra!r})")
    s = float(roots[np.argmin(np.abs(roots))])
    tau = T + s - phase
    v_next = -restitution * (velocity - g * tau) + (1.0 + restitution) * (rv + ra * s)
    return _done((s, float(v_next)), **x)


def impact_map_jacobian(racket_acceleration: float, g: float, restitution: float) -> NDArray:
    r"""Jacobian of :func:`impact_map` at its period-1 fixed point, in closed form.

    Linearizing the map about :math:`\delta = 0`, :math:`v^* = gT/2` with the racket velocity
    of Eq 6 at steady state gives

    .. math::
        J = \begin{pmatrix} 1 & (1+\alpha)/g \\
            (1+\alpha)\ddot r^* & \alpha^2 + (1+\alpha)^2 \ddot r^*/g \end{pmatrix},

    with :math:`\det J = \alpha^2` and :math:`\operatorname{tr} J = 1 + \alpha^2 +
    (1+\alpha)^2\ddot r^*/g`; it does not depend on the period.
    """
    x = _scalars(g=g, restitution=restitution, racket_acceleration=racket_acceleration)
    a, ra, g = x["restitution"], x["racket_acceleration"], x["g"]
    with _quiet(a, ra, g):
        J = np.array(
            [[1.0, (1.0 + a) / g], [(1.0 + a) * ra, a * a + (1.0 + a) ** 2 * ra / g]]
        )
    return _done(J, **x)


def passive_stability_bounds(g: float, restitution: float) -> tuple[float, float]:
    r"""Racket accelerations at impact for which the period-1 pattern is passively stable.

    The eigenvalues of :func:`impact_map_jacobian` lie inside the unit circle iff

    .. math:: -\frac{2g(1+\alpha^2)}{(1+\alpha)^2} < \ddot r^* < 0.

    Returns
    -------
    (lower, upper)
        The open interval of stable racket accelerations (m/s^2).
    """
    x = _scalars(g=g, restitution=restitution)
    a = x["restitution"]
    return _done((-2.0 * x["g"] * (1.0 + a * a) / (1.0 + a) ** 2, 0.0), **x)


@dataclass(frozen=True)
class PeriodOneFixedPoint:
    """The period-1 fixed point of the impact map and its linear stability.

    Attributes
    ----------
    period
        Impact-to-impact period ``T`` (s).
    ball_velocity
        Ball velocity just after each impact, ``v* = gT/2`` (Eq 4).
    racket_velocity
        Racket velocity at impact, ``v* (1-a)/(1+a)`` (Eq 6 at steady state).
    racket_acceleration
        Racket acceleration at impact (m/s^2), the parameter of the analysis.
    jacobian
        2x2 Jacobian of the map in (phase, velocity).
    eigenvalues
        Its eigenvalues.
    stable
        True when every eigenvalue has modulus < 1.
    """

    period: float
    ball_velocity: float
    racket_velocity: float
    racket_acceleration: float
    jacobian: NDArray
    eigenvalues: NDArray
    stable: bool


def period_one_fixed_point(
    period: float, racket_acceleration: float, g: float, restitution: float
) -> PeriodOneFixedPoint:
    """Period-1 fixed point of :func:`impact_map` for a racket acceleration at impact.

    Parameters
    ----------
    period
        The period ``T`` (s, > 0).
    racket_acceleration
        Racket acceleration at the impact (m/s^2).
    g, restitution
        Gravity and coefficient of restitution.
    """
    x = _scalars(g=g, restitution=restitution, racket_acceleration=racket_acceleration,
                 period=period)
    V.positive("period", x["period"])
    g, restitution, period = x["g"], x["restitution"], x["period"]
    racket_acceleration = x["racket_acceleration"]
    v = float(g * period / 2.0)
    rv = v * (1.0 - restitution) / (1.0 + restitution)
    _done((v, rv), **x)
    J = impact_map_jacobian(racket_acceleration, g, restitution)
    eig = np.linalg.eigvals(J)
    return PeriodOneFixedPoint(
        period=float(period),
        ball_velocity=v,
        racket_velocity=rv,
        racket_acceleration=float(racket_acceleration),
        jacobian=J,
        eigenvalues=eig,
        stable=bool(np.all(np.abs(eig) < 1.0)),
    )
