r"""The sensory channel of a cycle: which states are observed, how noisily, and how late.

The paper's continuous layer observes the racket state exactly and at once. An
:class:`ObservationModel` states the channel of Todorov's (2005) problem statement instead,

.. math::
    y_t = H x_{t-d} + \omega_t + \sum_j \epsilon^j_t D_j x_{t-d},\qquad
    \hat x \leftarrow \hat x + K_t(y_t - \hat y_t) + \eta_t,

with additive observation noise :math:`\omega_t` (SD per output), state-dependent observation
noise :math:`D_j = s_j\,e_j e_j^\top H` (output ``j`` perturbed in proportion to its own
value), internal estimation noise :math:`\eta_t` on the estimate of the plant state, and a
sensory delay of :math:`d` grid steps. The first equation is Todorov's (2005) observation with
additive and state-dependent noise, applied to the delayed state; the second is the
correction of his estimator with internal noise (the whole estimator, and the variant that
corrects the current state, are in :mod:`ocbounce.numerics.estimation`). His covariances are
:math:`\Omega^\omega` (``ObservationModel.observation_cov``) and :math:`\Omega^\eta`
(``ObservationModel.estimation_cov``); the delay is not part of his statement. The delay is
implemented on the grid by augmenting the state with delayed copies of the plant state
(:func:`delay_augmented_system`):

.. math:: X_t = [z_t;\ x_{t-1};\ \dots;\ x_{t-d}],\qquad H_X = [0\ \cdots\ 0\ H],

so the filter estimates the delayed copies too and the control law acts on the estimate of the
current state through them.

Absent (``None``) the channel is off and the ``lqg`` solution is today's fully observed one,
bit for bit (:func:`ocbounce.numerics.estimation.solve_horizon` hands it to the existing kernels).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce.errors import ProblemError

__all__ = [
    "APPARATUS_DELAY",
    "DELAY_TOLERANCE",
    "ObservationModel",
    "apparatus_delay",
    "sensory_channel",
    "delay_steps",
    "AugmentedSystem",
    "delay_augmented_system",
]

APPARATUS_DELAY = 0.022
"""Delay (s) between the real and the virtual racket of the paper's apparatus: 22 +- 0.5 (SD)
ms, measured in a separate experiment (Ronsse et al. 2010, METHODS, *Experimental
apparatus*)."""

DELAY_TOLERANCE = 1e-6
"""Relative tolerance of ``delay / dt`` to a whole number of steps (:func:`delay_steps`)."""


MAX_MAGNITUDE = 1e100
"""Largest value of a noise SD, a delay or a step accepted (its square stays finite)."""

MAX_DELAY_STEPS = 1000
"""Longest sensory delay in grid steps (2 s on the 2-ms grid): the state grows by the plant's
size per step of delay."""


def _float(name: str, value: Any, *, positive: bool = False) -> float:
    """A finite real number (never a bool or a string), ``>= 0`` (``> 0`` with ``positive``)."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or value is None:
        raise ProblemError(name, value, "must be a real number")
    try:
        x = float(value)
    except (TypeError, ValueError, OverflowError):
        raise ProblemError(name, value, "must be a real number") from None
    if not math.isfinite(x):
        raise ProblemError(name, value, "must be finite")
    if abs(x) > MAX_MAGNITUDE:
        raise ProblemError(name, value, f"must be at most {MAX_MAGNITUDE:g} (its square, a "
                           "variance, must stay finite)")
    if positive and not x > 0:
        raise ProblemError(name, value, "must be > 0")
    if not x >= 0:
        raise ProblemError(name, value, "must be >= 0")
    return x


def _vector(name: str, value: Any, size: int) -> tuple[float, ...]:
    """A scalar (broadcast) or a sequence of ``size`` non-negative finite numbers."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or value is None:
        raise ProblemError(name, value, "must be a number or a sequence of numbers")
    arr = np.asarray(value, dtype=object)
    if arr.ndim == 0:
        return (_float(name, value),) * size
    if arr.ndim != 1 or arr.shape[0] != size:
        raise ProblemError(name, value, f"must be a number or {size} numbers (one per entry)")
    return tuple(_float(f"{name}[{i}]", v) for i, v in enumerate(arr.tolist()))


@dataclass(frozen=True, eq=False)
class ObservationModel:
    """An optional sensory channel of a cycle (Todorov 2005: sensory feedback and estimator).

    It states the observation of Todorov's (2005) problem statement,
    :math:`y_t = H x_t + \\omega_t + \\sum_j \\epsilon^j_t D_j x_t`, and his internal
    noise :math:`\\eta_t` of the estimator, on the state ``delay`` seconds old.

    Parameters
    ----------
    H
        Observation matrix on the plant state, ``(k, n_x)``; the plant state is the leading
        ``n_x`` entries of the grid's augmented state (``[r, r_dot, f]`` for the racket).
    outputs
        Names of the ``k`` outputs (default ``y0, y1, ...``).
    noise_sd
        Additive observation noise :math:`\\omega_t`, SD of each output per sample (units of
        the output, e.g. m and m/s); a scalar applies to every output. Todorov's
        :math:`\\Omega^\\omega` is the diagonal of the squares.
    state_noise
        State-dependent observation noise: output ``j`` gets :math:`s_j (Hx)_j \\varepsilon`
        (dimensionless :math:`s_j`; Todorov's :math:`D_j = s_j e_j e_j^\\top H`).
    estimation_noise
        Internal estimation noise :math:`\\eta_t`: SD per step of the noise added to the
        estimate of each plant state (units of the states); the known states (target,
        constant) are never perturbed. Todorov's :math:`\\Omega^\\eta` is the diagonal of the
        squares, on the plant state's block.
    delay
        Sensory delay (s); a multiple of the grid step (:func:`delay_steps`).
    delay_parameter
        The name the delay goes by in error messages (default ``"delay"``; a formulation
        sets the name of its own option, e.g. ``"sensory_delay"``); not part of the model
        (equality ignores it).

    Raises
    ------
    ProblemError
        Naming the parameter and its value (shapes, non-finite, negative numbers, booleans).
    """

    H: NDArray
    outputs: tuple[str, ...] = ()
    noise_sd: Any = 0.0
    state_noise: Any = 0.0
    estimation_noise: Any = 0.0
    delay: float = 0.0
    delay_parameter: str = field(default="delay", compare=False)
    _sd: tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]] = field(
        default=((), (), ()), init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        H = self.H
        if isinstance(H, (bool, np.bool_, str, bytes)) or H is None:
            raise ProblemError("H", H, "must be a (k, n_x) matrix of real numbers")
        try:
            Hm = np.array(H, dtype=float, ndmin=2)
        except (TypeError, ValueError):
            raise ProblemError("H", H, "must be a (k, n_x) matrix of real numbers") from None
        if np.asarray(H).dtype == bool:
            raise ProblemError("H", H, "must be real numbers, not booleans")
        if Hm.ndim != 2 or Hm.size == 0:
            raise ProblemError("H", H, "must be a non-empty (k, n_x) matrix")
        if not np.all(np.isfinite(Hm)):
            raise ProblemError("H", H, "must be finite")
        Hm.setflags(write=False)
        object.__setattr__(self, "H", Hm)
        k = Hm.shape[0]
        names = tuple(self.outputs) if self.outputs else tuple(f"y{i}" for i in range(k))
        if len(names) != k or not all(isinstance(s, str) and s for s in names):
            raise ProblemError("outputs", self.outputs, f"must be {k} non-empty names")
        object.__setattr__(self, "outputs", names)
        if not (isinstance(self.delay_parameter, str) and self.delay_parameter):
            raise ProblemError("delay_parameter", self.delay_parameter, "must be a name")
        object.__setattr__(self, "delay", _float(self.delay_parameter, self.delay))
        sds = (_vector("noise_sd", self.noise_sd, k), _vector("state_noise", self.state_noise, k),
               _vector("estimation_noise", self.estimation_noise, Hm.shape[1]))
        object.__setattr__(self, "_sd", sds)

    def _key(self) -> tuple:
        return (self.H.shape, self.H.tobytes(), self.outputs, self._sd, self.delay)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ObservationModel):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    # ------------------------------------------------------------------ views
    @property
    def n_outputs(self) -> int:
        return int(self.H.shape[0])

    @property
    def n_plant(self) -> int:
        """Size ``n_x`` of the plant state the channel observes."""
        return int(self.H.shape[1])

    @property
    def observation_cov(self) -> NDArray:
        """``(k, k)`` covariance of the additive observation noise per sample."""
        return np.diag(np.square(self._sd[0]))

    @property
    def state_noise_scales(self) -> NDArray:
        return np.array(self._sd[1])

    @property
    def estimation_cov(self) -> NDArray:
        """``(n_x, n_x)`` covariance per step of the internal estimation noise."""
        return np.diag(np.square(self._sd[2]))

    @classmethod
    def racket(cls, *, position_sd: float = 0.0, velocity_sd: float | None = None,
               state_noise: float = 0.0, estimation_noise: Any = 0.0,
               delay: float = 0.0, delay_parameter: str = "delay",
               plant: Any = None) -> ObservationModel:
        """The racket position (and velocity, when ``velocity_sd`` is given) seen through the
        channel; the plant state is ``[r, r_dot, f]``, or that of ``plant``.

        Parameters
        ----------
        position_sd
            Observation noise SD of the position (m).
        velocity_sd
            Observation noise SD of the velocity (m/s); ``None`` leaves the velocity
            unobserved.
        state_noise, estimation_noise, delay, delay_parameter
            As in :class:`ObservationModel`.
        plant
            A :class:`~ocbounce.statement.plant.Plant` whose position and velocity states are
            observed (default: the racket of Eqs 8-9).
        """
        states, pos, vel = (("r", "r_dot", "f"), "r", "r_dot") if plant is None else (
            plant.states, plant.position, plant.velocity)
        outputs = (pos,) if velocity_sd is None else (pos, vel)
        H = np.array([[1.0 if s == o else 0.0 for s in states] for o in outputs])
        noise_sd = position_sd if velocity_sd is None else (position_sd, velocity_sd)
        return cls(H=H, outputs=outputs, noise_sd=noise_sd, state_noise=state_noise,
                   estimation_noise=estimation_noise, delay=delay,
                   delay_parameter=delay_parameter)


def apparatus_delay(extra: float = 0.0) -> float:
    """The sensory delay (s) of the paper's display: :data:`APPARATUS_DELAY` (22 ms, METHODS)
    plus ``extra`` seconds (e.g. a visual processing delay)."""
    return APPARATUS_DELAY + _float("extra", extra)


def sensory_channel(delay: float | str = 0.0, position_sd: float | None = None,
                    velocity_sd: float | None = None, *, state_noise: float = 0.0,
                    estimation_noise: Any = 0.0, plant: Any = None) -> ObservationModel | None:
    """The racket's sensory channel as a formulation option states it; ``None`` (off, the
    paper's fully observed model bit for bit) when there is no delay and no observed output.

    Parameters
    ----------
    delay
        Sensory delay (s), or ``"apparatus"`` for the display delay of the paper's apparatus
        (:data:`APPARATUS_DELAY`, 22 ms, METHODS).
    position_sd, velocity_sd
        Observation noise SD of the racket position (m) and velocity (m/s); ``velocity_sd=None``
        leaves the velocity unobserved. With neither given, a delay alone shows the position
        and the velocity without noise.
    state_noise, estimation_noise
        As in :class:`ObservationModel`.
    plant
        The plant whose position and velocity are observed (default: the racket of Eqs 8-9;
        see :meth:`ObservationModel.racket`).

    Raises
    ------
    ProblemError
        ``sensory_noise``: the position alone without any noise (SD 0, or an SD whose variance
        underflows to 0 such as 1e-300; no state-dependent noise). The simulation's filter
        would divide rounding errors there (the estimation layer takes the noise-free limit);
        give the position an SD > 0 (e.g. 1e-6 m) or observe the velocity too.
    """
    if isinstance(delay, str):
        if delay != "apparatus":
            raise ProblemError("sensory_delay", delay, "must be a delay in s or 'apparatus'")
        delay = APPARATUS_DELAY
    delay = _float("sensory_delay", delay)
    if position_sd is None and velocity_sd is None:
        if delay == 0:
            return None
        position_sd = velocity_sd = 0.0  # the delay alone: the state seen late, exactly
    if velocity_sd is None and position_sd is not None and state_noise == 0:
        sd = _float("sensory_noise", position_sd)
        if sd * sd == 0:  # SD 0 or a variance that underflows (1e-300): the same model
            raise ProblemError(
                "sensory_noise", {"position": position_sd},
                "observes the position alone without noise, which the estimator cannot "
                "filter (its innovation variance vanishes, and the gain divides rounding "
                "errors)", "give the position an SD > 0, e.g. 1e-6 m, or observe the velocity "
                "too: {'position': 0.0, 'velocity': 0.0}")
    return ObservationModel.racket(
        position_sd=0.0 if position_sd is None else position_sd, velocity_sd=velocity_sd,
        state_noise=state_noise, estimation_noise=estimation_noise, delay=delay,
        delay_parameter="sensory_delay", plant=plant)


def delay_steps(delay: float, dt: float, name: str = "delay") -> int:
    """The delay as a whole number of grid steps, ``round(delay / dt)`` (``name``: the
    parameter the errors name).

    Raises
    ------
    ProblemError
        If ``delay / dt`` is not within :data:`DELAY_TOLERANCE` (relative) of a whole number
        (the message names the two nearest delays the grid can represent).
    """
    delay = _float(name, delay)
    dt = _float("dt", dt, positive=True)
    n = delay / dt
    d = int(round(n))
    if abs(n - d) > DELAY_TOLERANCE * max(1.0, n):
        lo, hi = math.floor(n), math.ceil(n)
        raise ProblemError(name, delay, f"must be a whole number of grid steps dt={dt:g} s",
                           f"use {lo * dt:.6g} s or {hi * dt:.6g} s, or a dt dividing it")
    if d > MAX_DELAY_STEPS:
        raise ProblemError(name, delay, f"must be at most {MAX_DELAY_STEPS} grid steps "
                           f"({MAX_DELAY_STEPS * dt:g} s at dt={dt:g} s)",
                           "each step of delay adds the plant's states to the estimated state")
    return d


@dataclass(frozen=True)
class AugmentedSystem:
    """The delay-augmented discrete system of a horizon (per-step lists, time order).

    The augmented state is ``X = [z; x_{t-1}; ...; x_{t-d}]`` of size ``n = n_z + d n_x``.

    Attributes
    ----------
    A, B
        ``(N, n, n)`` and ``(N, n, m)``.
    C
        ``(N, c, n, m)``: control-dependent noise matrices, ``x+ = A x + B u + xi + sum_i
        eps_i C_i u`` (Todorov's 2005 dynamics with control-dependent and additive noise;
        here ``c = 1`` and ``C_1`` is the grid's ``sqrt(kappa) B``).
    W
        ``(N, n + m, n + m)`` stage weights on ``[X; u]`` (zero on the delayed copies).
    Wf
        ``(n, n)`` terminal weight.
    process_cov
        ``(N, n, n)`` additive motor noise covariance per step (zero unless given): Todorov's
        ``Omega^xi``.
    H
        ``(k, n)`` observation of the oldest copy (``x_{t-d}``): Todorov's ``H`` on the
        augmented state.
    D
        ``(k, k, n)``: ``D[j]`` the state-dependent observation noise matrix of output ``j``
        (Todorov's ``D_j``).
    obs_cov
        ``(k, k)`` additive observation noise covariance (Todorov's ``Omega^omega``).
    est_cov
        ``(n, n)`` internal estimation noise covariance (on the estimate of ``x_t`` only;
        Todorov's ``Omega^eta``).
    n_z, n_x, d
        Size of the grid's state, of the plant state and the delay in steps.
    """

    A: NDArray
    B: NDArray
    C: NDArray
    W: NDArray
    Wf: NDArray
    process_cov: NDArray
    H: NDArray
    D: NDArray
    obs_cov: NDArray
    est_cov: NDArray
    n_z: int
    n_x: int
    d: int

    @property
    def n(self) -> int:
        return int(self.A.shape[1])

    @property
    def m(self) -> int:
        return int(self.B.shape[2])

    @property
    def N(self) -> int:
        return int(self.A.shape[0])

    def initial_state(self, z0: NDArray, history: NDArray | None = None) -> NDArray:
        """``X_0 = [z_0; x_{-1}; ...; x_{-d}]``; the history defaults to ``x_0`` repeated
        (``history`` is ``(d, n_x)``, most recent first)."""
        z0 = np.asarray(z0, dtype=float).ravel()
        if z0.shape != (self.n_z,):
            raise ProblemError("z0", z0, f"must have {self.n_z} entries")
        if history is None:
            hist = np.tile(z0[: self.n_x], self.d)
        else:
            hist = np.asarray(history, dtype=float)
            if hist.shape != (self.d, self.n_x):
                raise ProblemError("history", history, f"must be ({self.d}, {self.n_x})")
            hist = hist.ravel()
        return np.concatenate([z0, hist])


def _grid_matrices(A: Any, B: Any, W: Any, Wf: Any
                   ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """The per-step matrices of :func:`delay_augmented_system` as float arrays of matching
    shapes (``B`` ``(N, n_z)`` read as one input), all finite."""
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    W = np.asarray(W, dtype=float)
    Wf = np.asarray(Wf, dtype=float)
    if A.ndim != 3 or A.shape[1] != A.shape[2]:
        raise ProblemError("A", A.shape, "must be (N, n, n) per-step matrices")
    N, n_z, _ = A.shape
    if B.ndim == 2:
        B = B[:, :, None]
    if B.ndim != 3 or B.shape[:2] != (N, n_z):
        raise ProblemError("B", B.shape, f"must be ({N}, {n_z}, m)")
    m = B.shape[2]
    if W.shape != (N, n_z + m, n_z + m):
        raise ProblemError("W", W.shape, f"must be ({N}, {n_z + m}, {n_z + m})")
    if Wf.shape != (n_z, n_z):
        raise ProblemError("Wf", Wf.shape, f"must be ({n_z}, {n_z})")
    for name, M in (("A", A), ("B", B), ("W", W), ("Wf", Wf)):
        if not np.all(np.isfinite(M)):
            raise ProblemError(name, "non-finite entries", "must be finite")
    return A, B, W, Wf


def _check_plant_part(A: NDArray, B: NDArray, observation: Any) -> None:
    """``observation`` is an :class:`ObservationModel` of at most the grid's states, and the
    entries after its plant states (target, constant) are not driven by them."""
    if not isinstance(observation, ObservationModel):
        raise ProblemError("observation", observation, "must be an ObservationModel")
    n_x, n_z = observation.n_plant, A.shape[1]
    if n_x > n_z:
        raise ProblemError("observation.H", observation.H.shape,
                           f"observes {n_x} plant states, more than the {n_z} of the grid")
    if np.any(A[:, n_x:, :n_x] != 0) or np.any(B[:, n_x:] != 0):
        raise ProblemError("A", "known states driven by the plant",
                           f"the entries after the {n_x} plant states must not depend on them")


def _delay_dynamics(A: NDArray, B: NDArray, n_x: int, d: int) -> tuple[NDArray, NDArray]:
    """``A`` and ``B`` on ``X = [z; x_{t-1}; ...; x_{t-d}]``: the history shifted one step
    (``x_{t-1} <- x_t``, ...), the input driving ``z`` alone."""
    N, n_z, m = B.shape
    n = n_z + d * n_x
    Aa = np.zeros((N, n, n))
    Aa[:, :n_z, :n_z] = A
    if d:
        Aa[:, n_z:n_z + n_x, :n_x] = np.eye(n_x)  # x_{t-1} <- x_t
        for j in range(1, d):
            r = n_z + j * n_x
            Aa[:, r:r + n_x, r - n_x:r] = np.eye(n_x)
    Ba = np.zeros((N, n, m))
    Ba[:, :n_z] = B
    return Aa, Ba


def _delay_weights(W: NDArray, Wf: NDArray, n: int) -> tuple[NDArray, NDArray]:
    """The stage weights on ``[X; u]`` and the terminal weight on ``X`` (the history
    unweighted)."""
    N, n_z = W.shape[0], Wf.shape[0]
    m = W.shape[1] - n_z
    Wa = np.zeros((N, n + m, n + m))
    Wa[:, :n_z, :n_z] = W[:, :n_z, :n_z]
    Wa[:, :n_z, n:] = W[:, :n_z, n_z:]
    Wa[:, n:, :n_z] = W[:, n_z:, :n_z]
    Wa[:, n:, n:] = W[:, n_z:, n_z:]
    Wfa = np.zeros((n, n))
    Wfa[:n_z, :n_z] = Wf
    return Wa, Wfa


def _process_cov(process_cov: NDArray | None, N: int, n: int, n_x: int) -> NDArray:
    """The additive noise covariance per step ``(N, n, n)`` on the plant state."""
    Q = np.zeros((N, n, n))
    if process_cov is not None:
        P = np.asarray(process_cov, dtype=float)
        if P.shape != (n_x, n_x) or not np.all(np.isfinite(P)) or np.min(
                np.linalg.eigvalsh(0.5 * (P + P.T))) < -1e-15 * max(1.0, np.abs(P).max()):
            raise ProblemError("process_cov", process_cov,
                               f"must be a ({n_x}, {n_x}) positive semidefinite matrix")
        Q[:, :n_x, :n_x] = 0.5 * (P + P.T)
    return Q


def _delayed_observation(observation: ObservationModel, n_z: int, n: int, d: int
                         ) -> tuple[NDArray, NDArray]:
    """``H`` on ``X`` (reading the state ``d`` steps back, ``x_t`` without delay) and the
    state-dependent observation noise ``D`` ``(k, k, n)``."""
    n_x = observation.n_plant
    k = observation.n_outputs
    col = n_z + (d - 1) * n_x if d else 0
    Ha = np.zeros((k, n))
    Ha[:, col:col + n_x] = observation.H
    s = observation.state_noise_scales
    D = np.zeros((k, k, n))
    for j in range(k):
        D[j, j] = s[j] * Ha[j]
    return Ha, D


def delay_augmented_system(
    A: Sequence[NDArray] | NDArray,
    B: Sequence[NDArray] | NDArray,
    W: Sequence[NDArray] | NDArray,
    Wf: NDArray,
    observation: ObservationModel,
    dt: float,
    *,
    kappa: Sequence[float] | NDArray | float = 0.0,
    process_cov: NDArray | None = None,
) -> AugmentedSystem:
    """Build the delay-augmented discrete system from per-step grid matrices.

    Parameters
    ----------
    A, B
        Per-step ``(N, n_z, n_z)`` and ``(N, n_z, m)`` matrices (or lists), e.g.
        ``[s.A for s in grid.steps(N)]``; the plant state is the leading ``observation.n_plant``
        entries, and the other entries (target, constant) must not be driven by it.
    W
        Per-step ``(N, n_z + m, n_z + m)`` stage weights on ``[z; u]``.
    Wf
        ``(n_z, n_z)`` terminal weight.
    observation
        The sensory channel.
    dt
        Grid step (s), to convert the delay into steps (:func:`delay_steps`).
    kappa
        Variance factor of the control-multiplicative noise of each step (scalar or ``(N,)``);
        the noise matrix is ``sqrt(kappa) B`` (Eq 10 of the paper): one control-dependent
        noise source ``C_1`` of Todorov's (2005) dynamics, one scalar noise scaling the whole
        command.
    process_cov
        ``(n_x, n_x)`` additive motor noise covariance per step on the plant state (default 0).

    Returns
    -------
    AugmentedSystem
    """
    A, B, W, Wf = _grid_matrices(A, B, W, Wf)
    N, n_z, m = B.shape
    _check_plant_part(A, B, observation)
    n_x = observation.n_plant
    kap = np.broadcast_to(np.asarray(kappa, dtype=float), (N,))
    if not np.all(np.isfinite(kap)) or np.any(kap < 0):
        raise ProblemError("kappa", kappa, "must be finite and >= 0")
    d = delay_steps(observation.delay, dt, observation.delay_parameter)
    n = n_z + d * n_x
    Aa, Ba = _delay_dynamics(A, B, n_x, d)
    C = (np.sqrt(kap)[:, None, None] * Ba)[:, None]  # (N, 1, n, m)
    Wa, Wfa = _delay_weights(W, Wf, n)
    Q = _process_cov(process_cov, N, n, n_x)
    Ha, D = _delayed_observation(observation, n_z, n, d)
    E = np.zeros((n, n))
    E[:n_x, :n_x] = observation.estimation_cov
    return AugmentedSystem(A=Aa, B=Ba, C=C, W=Wa, Wf=Wfa, process_cov=Q, H=Ha, D=D,
                           obs_cov=observation.observation_cov, est_cov=E, n_z=n_z, n_x=n_x,
                           d=d)
