"""Between the model and the hand: smoothing, joint limits, speed limits, the safe pose.

Whatever the sink, angles pass through a guard before they leave the host.
:class:`JointGuard` clamps every joint to its limits and limits how far it may
move since the previous output (``max_speed_dps * dt``, with ``dt`` at most
``max_step_s``); NaN or infinite inputs hold the previous output.  ``silent`` /
``safe_pose_due`` tell the caller when the input has been quiet for longer than
the silence timeout (250 ms by default).  :class:`Guard` adds the optional
One-Euro smoothing (the authors' choice: min cutoff 1 Hz, beta 0.4) in front, as
the daemon uses it.

Where the hand is, as the guard sees it: at the safe pose after construction and
``reset`` (a hand that received nothing for its failsafe timeout is there), after
``enter_safe_pose``, and after any silence of ``silence_s`` or more between two
outputs (the hand's writer thread and its firmware send it there by themselves).
From there the next outputs move at the speed limit, so every gap in predictions
— a stall, a reload, NaN or artifact windows, a frozen process — ends in the same
ramp from the safe pose.

**One clock.** Every time a guard is given (``apply``, ``enter_safe_pose``,
``silent``) must come from the same clock; the caller owns it
(:class:`edge.pipeline.Pipeline` passes the monotonic clock on a live source and
the sample clock in an offline replay). A time at or before the previous one
allows no motion.

Pure numpy; arrays are allocated once in the constructors.
"""

from __future__ import annotations

import logging
import math

import numpy as np

logger = logging.getLogger(__name__)


class OneEuro:
    """One-Euro filter over a vector of joints (Casiez et al., 2012).

    Parameters
    ----------
    n : int
        Number of joints.
    min_cutoff : float
        Cutoff (Hz) at rest.
    beta : float
        Cutoff increase per unit of speed (deg/s).
    d_cutoff : float
        Cutoff (Hz) of the speed estimate.
    """

    def __init__(self, n, min_cutoff=1.0, beta=0.4, d_cutoff=1.0):
        for name, value, low in (("min_cutoff", min_cutoff, "> 0"), ("d_cutoff", d_cutoff, "> 0"),
                                 ("beta", beta, ">= 0")):
            ok = isinstance(value, (int, float)) and math.isfinite(value) and \
                (value > 0 if low == "> 0" else value >= 0)
            if not ok:
                raise ValueError(f"One-Euro {name} must be a finite number {low}, got {value!r}")
        self.min_cutoff, self.beta, self.d_cutoff = float(min_cutoff), float(beta), float(d_cutoff)
        self._x = np.zeros(n)
        self._dx = np.zeros(n)
        self._cut = np.zeros(n)
        self._alpha = np.zeros(n)
        self._t = None

    def reset(self):
        self._t = None

    @staticmethod
    def _a(cutoff, dt):
        tau = 1.0 / (2 * math.pi * cutoff)
        return 1.0 / (1.0 + tau / dt)

    def __call__(self, x, t):
        if self._t is None or t <= self._t:
            self._x[:] = x
            self._dx[:] = 0.0
            self._t = t
            return self._x
        dt = t - self._t
        self._t = t
        a_d = self._a(self.d_cutoff, dt)
        self._dx += a_d * ((x - self._x) / dt - self._dx)
        np.abs(self._dx, out=self._cut)
        self._cut *= self.beta
        self._cut += self.min_cutoff
        # alpha = 1 / (1 + tau/dt), tau = 1 / (2 pi cutoff)
        np.multiply(self._cut, 2 * math.pi * dt, out=self._alpha)
        self._alpha /= 1.0 + self._alpha
        self._x += self._alpha * (x - self._x)
        return self._x


DEFAULT_SILENCE_S = 0.25
DEFAULT_MAX_STEP_S = 0.1


def _as_vector(name: str, value: float | np.ndarray, n: int | None) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)
    if arr.ndim == 0 and n is not None:
        arr = np.full(n, float(arr))
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a scalar or have shape (n_joints,), got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name} has {arr.shape[0]} values, expected {n} (one per joint)")
    return arr


class JointGuard:
    """Clamp and rate-limit joint angles, and time the safe pose after a silence.

    Parameters
    ----------
    lower_deg, upper_deg : ndarray, shape (n_joints,)
        Joint limits in degrees, ``lower_deg <= upper_deg``.
    max_speed_dps : float or ndarray, shape (n_joints,)
        Largest angular speed in degrees per second, > 0 (``np.inf`` disables the limit).
    safe_pose_deg : ndarray, shape (n_joints,)
        The pose the hand goes to on a silence; must lie within the limits.
    silence_s : float
        Input silence, in seconds, after which the safe pose is due (0.25 by default).
    max_step_s : float
        The longest time one step of the speed limit credits (0.1 s, one hop at 10 Hz): after
        a gap the hand moves at most ``max_speed_dps * max_step_s`` in one output.

    Attributes
    ----------
    n_joints : int
    nonfinite_count : int
        Joint values that arrived as NaN or infinite and were replaced by the previous output
        (or the safe pose before any output).
    gaps : int
        Outputs that came after a silence of ``silence_s`` or more, so moved from the safe
        pose.
    """

    def __init__(
        self,
        lower_deg: np.ndarray,
        upper_deg: np.ndarray,
        max_speed_dps: float | np.ndarray,
        safe_pose_deg: np.ndarray,
        silence_s: float = DEFAULT_SILENCE_S,
        max_step_s: float = DEFAULT_MAX_STEP_S,
    ) -> None:
        lower = _as_vector("lower_deg", lower_deg, None)
        n = lower.shape[0]
        if n == 0:
            raise ValueError("lower_deg is empty; a guard needs at least one joint")
        upper = _as_vector("upper_deg", upper_deg, n)
        speed = _as_vector("max_speed_dps", max_speed_dps, n)
        safe = _as_vector("safe_pose_deg", safe_pose_deg, n)
        for name, arr in (("lower_deg", lower), ("upper_deg", upper), ("safe_pose_deg", safe)):
            if not np.isfinite(arr).all():
                bad = np.flatnonzero(~np.isfinite(arr)).tolist()
                raise ValueError(f"{name} must be finite; non-finite at joints {bad}")
        if (lower > upper).any():
            bad = np.flatnonzero(lower > upper).tolist()
            raise ValueError(f"lower_deg > upper_deg at joints {bad}")
        if np.isnan(speed).any() or (speed <= 0).any():
            bad = np.flatnonzero(~(speed > 0)).tolist()
            raise ValueError(
                f"max_speed_dps must be > 0 (np.inf for no limit); bad at joints {bad}"
            )
        outside = (safe < lower) | (safe > upper)
        if outside.any():
            raise ValueError(
                f"safe_pose_deg lies outside the joint limits at joints "
                f"{np.flatnonzero(outside).tolist()}"
            )
        if not (np.isfinite(silence_s) and silence_s > 0):
            raise ValueError(f"silence_s={silence_s!r} must be a positive number of seconds")
        if not (np.isfinite(max_step_s) and max_step_s > 0):
            raise ValueError(f"max_step_s={max_step_s!r} must be a positive number of seconds")

        self.n_joints = n
        self.lower_deg = lower
        self.upper_deg = upper
        self.max_speed_dps = speed
        self.safe_pose_deg = safe
        self.silence_s = float(silence_s)
        self.max_step_s = float(max_step_s)
        self.nonfinite_count = 0
        self.gaps = 0

        # Preallocated work arrays: apply() allocates nothing.
        self._out = np.empty(n, dtype=np.float64)
        self._prev = safe.copy()
        self._step = np.empty(n, dtype=np.float64)
        self._delta = np.empty(n, dtype=np.float64)
        self._bad = np.empty(n, dtype=bool)
        self._t_prev: float | None = None  # time of self._prev; None: not known
        self._t_input: float | None = None
        self._in_safe_pose = False

    def reset(self) -> None:
        """Forget the motion history: the hand is taken to be at the safe pose, and the next
        output moves from there at the speed limit."""
        self._prev[...] = self.safe_pose_deg
        self._t_prev = None
        self._t_input = None
        self._in_safe_pose = False

    def apply(
        self, angles_deg: np.ndarray, t_seconds: float, out: np.ndarray | None = None
    ) -> np.ndarray:
        """Clamp ``angles_deg`` to the limits and rate-limit it against the previous output.

        Parameters
        ----------
        angles_deg : ndarray, shape (n_joints,)
            Requested joint angles in degrees.
        t_seconds : float
            Time of this request on the guard's one clock. A time at or before the previous
            one allows no motion (the previous output is repeated); one ``silence_s`` or more
            after the previous request starts again from the safe pose.
        out : ndarray of float64, shape (n_joints,), optional
            Where to write the result. Without it the guard's own buffer is returned, which
            the next call overwrites.

        Returns
        -------
        guarded : ndarray of float64, shape (n_joints,)
        """
        a = np.asarray(angles_deg)
        if a.shape != (self.n_joints,):
            raise ValueError(f"angles_deg must have shape ({self.n_joints},), got {a.shape}")
        res = self._out if out is None else out
        if res.shape != (self.n_joints,):
            raise ValueError(f"out must have shape ({self.n_joints},), got {res.shape}")
        t = float(t_seconds)
        if self.gap(t):
            # silent for the failsafe timeout: the hand's writer and firmware sent it to the
            # safe pose by themselves, so that is where it moves from
            self._prev[...] = self.safe_pose_deg
            self.gaps += 1
        np.copyto(res, a, casting="unsafe")
        np.isfinite(res, out=self._bad)
        np.logical_not(self._bad, out=self._bad)
        if self._bad.any():
            self.nonfinite_count += int(self._bad.sum())
            np.copyto(res, self._prev, where=self._bad)
        np.clip(res, self.lower_deg, self.upper_deg, out=res)

        dt = self.max_step_s if self._t_prev is None else t - self._t_prev
        if dt <= -self.silence_s:
            # a guard fed by two clocks would hold its output for as long as they differ
            raise ValueError(f"guard time went back {-dt:.3f} s (t={t:.3f} after "
                             f"{self._t_prev:.3f}): every time given to one guard must come "
                             "from one clock")
        if dt <= 0.0:
            res[...] = self._prev
            t = self._t_prev
        else:
            np.multiply(self.max_speed_dps, min(dt, self.max_step_s), out=self._step)
            np.subtract(res, self._prev, out=self._delta)
            np.clip(self._delta, -self._step, self._step, out=self._delta)
            np.add(self._prev, self._delta, out=res)
        self._prev[...] = res
        self._t_prev = t
        self._t_input = float(t_seconds)
        self._in_safe_pose = False
        return res

    def gap(self, t: float) -> bool:
        """True when a request at ``t`` follows the previous one by ``silence_s`` or more."""
        return self._t_input is not None and t - self._t_input >= self.silence_s

    def silent(self, now: float) -> bool:
        """True when no input arrived for ``silence_s`` (or none at all yet)."""
        if self._t_input is None:
            return True
        return (now - self._t_input) >= self.silence_s

    def time_to_silence(self, now: float) -> float:
        """Seconds until the silence timeout expires (0 when already silent)."""
        if self._t_input is None:
            return 0.0
        return max(0.0, self._t_input + self.silence_s - now)

    def safe_pose_due(self, now: float) -> bool:
        """True once per silence: the first call after the input went quiet.

        When it returns True the guard assumes the hand goes to the safe pose, so the next
        ``apply`` moves away from the safe pose at the speed limit rather than from the last
        output. It re-arms on the next ``apply``.
        """
        if self._in_safe_pose or not self.silent(now):
            return False
        self.enter_safe_pose(now)
        return True

    def enter_safe_pose(self, now: float) -> None:
        """Record that the hand was sent to the safe pose at time ``now``."""
        self._prev[...] = self.safe_pose_deg
        self._t_prev = float(now)
        self._in_safe_pose = True
        logger.debug("safe pose at t=%.3f s", now)

    @property
    def in_safe_pose(self) -> bool:
        """True between a safe pose and the next ``apply``."""
        return self._in_safe_pose


class Guard(JointGuard):
    """The daemon's guard: optional smoothing, then :class:`JointGuard`.

    Parameters
    ----------
    lower, upper : ndarray, shape (n_joints,)
        Joint limits in degrees.
    max_speed_dps : float or None
        Maximum angular speed of any joint (deg/s); None disables the limit.
    safe_pose : ndarray, shape (n_joints,), optional
        Pose commanded on a stall or stop; default: 180° (interior angles: an open
        hand) clipped to the limits.
    safe_after_s : float
        Silence after the last prediction after which the safe pose is due.
    smoothing : OneEuro or None
    """

    def __init__(self, lower, upper, max_speed_dps=360.0, safe_pose=None, safe_after_s=0.25,
                 smoothing=None):
        lower = np.asarray(lower, dtype=float)
        upper = np.asarray(upper, dtype=float)
        if safe_pose is None:
            safe_pose = np.full_like(lower, 180.0)
        if lower.shape == upper.shape:
            safe_pose = np.clip(np.asarray(safe_pose, dtype=float), lower, np.maximum(lower,
                                                                                    upper))
        speed = np.inf if max_speed_dps in (None, 0) else max_speed_dps
        super().__init__(lower, upper, speed, safe_pose, safe_after_s)
        self.smoothing = smoothing

    @property
    def safe_pose(self):
        return self.safe_pose_deg

    @property
    def safe_after_s(self):
        return self.silence_s

    @property
    def max_speed(self):
        return float(self.max_speed_dps.max())

    @max_speed.setter
    def max_speed(self, value):
        self.max_speed_dps[:] = np.inf if value in (None, 0) else float(value)

    def reset(self):
        """Forget the motion history and the smoothing (the hand is taken to be at the safe
        pose: the next output moves from there at the speed limit)."""
        super().reset()
        if self.smoothing is not None:
            self.smoothing.reset()

    def apply(self, angles, t, out=None):
        """Guarded angles for model output ``angles`` at time ``t`` (seconds, the one clock)."""
        if self.smoothing is not None and self.gap(t):
            self.smoothing.reset()  # after a gap, smooth fresh angles only
        x = self.smoothing(angles, t) if self.smoothing is not None else angles
        return super().apply(x, t, out)

    def hold(self, pose, t):
        """Record that the safe pose was commanded at ``t``."""
        self.enter_safe_pose(t)

    def safe_due(self, last_prediction_t, now):
        """True when no prediction came for ``safe_after_s``."""
        return last_prediction_t is None or now - last_prediction_t >= self.silence_s
