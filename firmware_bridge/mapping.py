"""Map the 15 human joint angles to the 16 joints of a LEAP Hand, and radians to motor counts.

Conventions
-----------
Human side (the bundle's 15 angles, :data:`edge.joints.JOINT_NAMES`): interior joint
angles in degrees; a straight finger is about 180 deg and the angle shrinks as the joint flexes.

LEAP side (16 Dynamixel motors, ids 0-15): 0-11 are index, middle, ring, each
[MCP side, MCP forward, PIP, DIP]; 12-15 the thumb [CMC side, CMC forward, MCP, IP]. A LEAP
position of pi rad is the flat (open) hand and larger values close the joint; a motor turns
4096 counts per revolution, so 2048 counts = pi rad = flat.

Per LEAP joint ``j`` the mapping computes a *flexion* ``f_j`` in radians relative to flat
(0 = flat, positive closes), clips it and adds pi::

    f_j    = scale_j * radians(human[source_j]) + offset_rad_j   (or offset_rad_j, no source)
    f_j    = clip(f_j, min_rad_j, max_rad_j)
    leap_j = pi + f_j

With ``scale = -1`` and ``offset_rad = pi`` a straight human joint (180 deg) gives ``f = 0``,
the LEAP's flat position, and a flexed joint (interior angle below 180 deg) gives ``f > 0``,
which closes the LEAP joint: the signs agree.

The default is the authors' mapping: subtract 180 deg from every angle, add 90 deg for the
index, middle and ring MCP, convert to radians and negate (``scale=-1``, ``offset_rad=pi`` or
``pi/2`` for those three MCPs); thumb CMC, MCP and IP drive the LEAP thumb's CMC forward, MCP
and IP, clipped to 0-75 deg (CMC) and 0-95 deg (MCP, IP); the pinky is ignored; the side
(abduction) joints, which the 15 angles do not describe, are held at a neutral ``f = 0``.

The +90 deg MCP offset reflects how the recordings measure the MCP: its proximal point is the
palm centre, so the MCP interior angle of a straight finger is well below 180 deg. With the
offset an MCP interior angle of 90 deg maps to flat, and larger angles ask for a slight
hyperextension that the MCP's ``min_rad`` clips. Check the MCP angle of your own recordings at
a relaxed open hand and set the MCP ``offset_rad`` (= radians(that angle)) if needed, or use
:meth:`LeapMapping.calibrated` with a recorded open-hand pose, which does this for every joint.

Every joint can be overridden from a plain dict (e.g. read from YAML), see
:meth:`LeapMapping.from_dict`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from .interface import JOINT_NAMES, N_JOINTS

logger = logging.getLogger(__name__)

__all__ = [
    "LEAP_JOINT_NAMES",
    "N_LEAP_JOINTS",
    "LEAP_SIDE_JOINTS",
    "COUNTS_PER_REV",
    "FLAT_RAD",
    "JointMap",
    "LeapMapping",
    "radians_to_counts",
    "counts_to_radians",
]

LEAP_JOINT_NAMES: tuple[str, ...] = (
    "index_mcp_side",
    "index_mcp_forward",
    "index_pip",
    "index_dip",
    "middle_mcp_side",
    "middle_mcp_forward",
    "middle_pip",
    "middle_dip",
    "ring_mcp_side",
    "ring_mcp_forward",
    "ring_pip",
    "ring_dip",
    "thumb_cmc_side",
    "thumb_cmc_forward",
    "thumb_mcp",
    "thumb_ip",
)
N_LEAP_JOINTS = len(LEAP_JOINT_NAMES)
LEAP_SIDE_JOINTS = (0, 4, 8)  # finger abduction motors (their P gain is scaled down)
COUNTS_PER_REV = 4096
FLAT_RAD = math.pi
_COUNTS_MAX = COUNTS_PER_REV - 1

JOINT_KEYS = ("source", "scale", "offset_rad", "min_rad", "max_rad")
TOP_KEYS = ("joints", "safe_pose_rad")


def radians_to_counts(rad: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """LEAP radians (pi = flat) to Dynamixel position counts (2048 = pi), clipped to 0..4095.

    Parameters
    ----------
    rad : ndarray, shape (n,)
    out : ndarray of int64, shape (n,), optional

    Returns
    -------
    counts : ndarray of int64, shape (n,)
    """
    r = np.asarray(rad, dtype=np.float64)
    if out is None:
        out = np.empty(r.shape, dtype=np.int64)
    out[...] = np.clip(np.rint(r * (COUNTS_PER_REV / (2.0 * math.pi))), 0, _COUNTS_MAX)
    return out


def counts_to_radians(counts: np.ndarray) -> np.ndarray:
    """Dynamixel position counts to LEAP radians, ndarray of float64 with the input's shape."""
    return np.asarray(counts, dtype=np.float64) * (2.0 * math.pi / COUNTS_PER_REV)


@dataclass(frozen=True)
class JointMap:
    """How one LEAP joint follows the human angles (see the module docstring).

    Attributes
    ----------
    source : int or None
        Index into the 15 human angles, or None for a joint held at ``offset_rad``.
    scale : float
        Multiplies the human angle in radians (-1: interior angle to flexion).
    offset_rad : float
        Added after scaling; the flexion of a constant joint.
    min_rad, max_rad : float
        Flexion limits in radians relative to flat.
    """

    source: int | None
    scale: float = -1.0
    offset_rad: float = math.pi
    min_rad: float = -0.3
    max_rad: float = 2.0


def _deg(x: float) -> float:
    return math.radians(x)


def _authors_joints() -> tuple[JointMap, ...]:
    idx = {name: i for i, name in enumerate(JOINT_NAMES)}
    # Approximate LEAP Hand joint ranges (flexion, rad relative to flat); check your hand.
    side = JointMap(source=None, scale=0.0, offset_rad=0.0, min_rad=-1.047, max_rad=1.047)
    joints: list[JointMap] = []
    for finger in ("Index", "Middle", "Ring"):
        joints.append(side)
        joints.append(
            JointMap(idx[f"{finger}_MCP"], -1.0, math.pi / 2.0, min_rad=-0.314, max_rad=2.23)
        )
        joints.append(JointMap(idx[f"{finger}_PIP"], -1.0, math.pi, min_rad=-0.506, max_rad=1.885))
        joints.append(JointMap(idx[f"{finger}_DIP"], -1.0, math.pi, min_rad=-0.366, max_rad=2.042))
    joints.append(JointMap(source=None, scale=0.0, offset_rad=0.0, min_rad=-0.349, max_rad=2.094))
    joints.append(JointMap(idx["Thumb_CMC"], -1.0, math.pi, min_rad=0.0, max_rad=_deg(75.0)))
    joints.append(JointMap(idx["Thumb_MCP"], -1.0, math.pi, min_rad=0.0, max_rad=_deg(95.0)))
    joints.append(JointMap(idx["Thumb_IP"], -1.0, math.pi, min_rad=0.0, max_rad=_deg(95.0)))
    return tuple(joints)


def _leap_index(key: Any) -> int:
    if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
        i = int(key)
    elif isinstance(key, str) and key.strip().isdigit():
        i = int(key.strip())
    elif isinstance(key, str) and key.strip().lower() in LEAP_JOINT_NAMES:
        return LEAP_JOINT_NAMES.index(key.strip().lower())
    else:
        raise ValueError(
            f"unknown LEAP joint {key!r}; use an id 0..{N_LEAP_JOINTS - 1} or one of "
            + ", ".join(LEAP_JOINT_NAMES)
        )
    if not 0 <= i < N_LEAP_JOINTS:
        raise ValueError(f"LEAP joint id {i} is out of range 0..{N_LEAP_JOINTS - 1}")
    return i


def _source_index(value: Any, where: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        i = int(value)
        if not 0 <= i < N_JOINTS:
            raise ValueError(f"{where}.source={i} is out of range 0..{N_JOINTS - 1}")
        return i
    if isinstance(value, str):
        for i, name in enumerate(JOINT_NAMES):
            if name.lower() == value.strip().lower():
                return i
    raise ValueError(
        f"{where}.source={value!r} is not a joint index 0..{N_JOINTS - 1}, null, or one of "
        + ", ".join(JOINT_NAMES)
    )


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{where}={value!r} must be a number")
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"{where}={value!r} must be finite")
    return x


class LeapMapping:
    """The human-to-LEAP joint mapping, vectorised; see the module docstring.

    Parameters
    ----------
    joints : sequence of JointMap, length 16, optional
        One entry per LEAP joint in LEAP order; the authors' mapping by default.
    safe_pose_rad : ndarray, shape (16,), optional
        Safe pose as flexion relative to flat (0 = open hand, the default); within limits.
    """

    def __init__(
        self,
        joints: tuple[JointMap, ...] | list[JointMap] | None = None,
        safe_pose_rad: np.ndarray | None = None,
    ) -> None:
        joints = tuple(_authors_joints() if joints is None else joints)
        if len(joints) != N_LEAP_JOINTS:
            raise ValueError(f"a LEAP mapping needs {N_LEAP_JOINTS} joints, got {len(joints)}")
        for j, jm in enumerate(joints):
            name = LEAP_JOINT_NAMES[j]
            if jm.min_rad > jm.max_rad:
                raise ValueError(
                    f"joints.{name}: min_rad={jm.min_rad} is above max_rad={jm.max_rad}"
                )
            if jm.source is not None and not 0 <= jm.source < N_JOINTS:
                raise ValueError(f"joints.{name}.source={jm.source} is out of range 0..14")
            lo = FLAT_RAD + jm.min_rad
            hi = FLAT_RAD + jm.max_rad
            if lo < 0.0 or hi > 2.0 * math.pi:
                raise ValueError(
                    f"joints.{name}: limits {jm.min_rad}..{jm.max_rad} rad leave one motor turn "
                    "(-pi..pi relative to flat)"
                )
        self.joints = joints
        self._src = np.array([0 if jm.source is None else jm.source for jm in joints])
        self._scale = np.array([0.0 if jm.source is None else jm.scale for jm in joints])
        self._offset = np.array([jm.offset_rad for jm in joints])
        self._min = np.array([jm.min_rad for jm in joints])
        self._max = np.array([jm.max_rad for jm in joints])
        safe = np.zeros(N_LEAP_JOINTS) if safe_pose_rad is None else np.array(safe_pose_rad, float)
        if safe.shape != (N_LEAP_JOINTS,):
            raise ValueError(f"safe_pose_rad must have shape ({N_LEAP_JOINTS},), got {safe.shape}")
        outside = (safe < self._min) | (safe > self._max) | ~np.isfinite(safe)
        if outside.any():
            names = [LEAP_JOINT_NAMES[i] for i in np.flatnonzero(outside)]
            raise ValueError(f"safe_pose_rad lies outside the joint limits at {names}")
        self.safe_pose_flex_rad = safe
        self._work = np.empty(N_LEAP_JOINTS, dtype=np.float64)

    # ------------------------------------------------------------------ construction

    @classmethod
    def authors_default(cls) -> LeapMapping:
        """The authors' mapping (module docstring) with an open-hand safe pose."""
        return cls()

    @classmethod
    def from_dict(cls, config: Mapping[str, Any] | None) -> LeapMapping:
        """Build a mapping from a plain dict, starting from the authors' mapping.

        Parameters
        ----------
        config : mapping
            ``{"joints": {JOINT: {KEY: VALUE}}, "safe_pose_rad": ...}``, both optional.
            JOINT is a LEAP id (0-15, int or digit string) or a name of
            :data:`LEAP_JOINT_NAMES`; KEY is one of ``source`` (index 0-14, a human joint
            name, or null to hold the joint at ``offset_rad``), ``scale``, ``offset_rad``,
            ``min_rad``, ``max_rad``; keys not given keep their default. ``safe_pose_rad`` is
            a list of 16 flexions or a ``{JOINT: value}`` mapping.

        Raises
        ------
        ValueError
            Naming the bad key or value and the allowed ones.
        """
        if config is None:
            return cls()
        if not isinstance(config, Mapping):
            raise ValueError(f"LEAP mapping config must be a mapping, got {type(config).__name__}")
        unknown = [k for k in config if k not in TOP_KEYS]
        if unknown:
            raise ValueError(
                f"unknown LEAP mapping key(s) {unknown}; allowed: {', '.join(TOP_KEYS)}"
            )
        joints = list(_authors_joints())
        joint_cfg = config.get("joints") or {}
        if not isinstance(joint_cfg, Mapping):
            raise ValueError(
                f"joints must map a LEAP joint to its settings, got {type(joint_cfg).__name__}"
            )
        for key, settings in joint_cfg.items():
            j = _leap_index(key)
            where = f"joints.{LEAP_JOINT_NAMES[j]}"
            if not isinstance(settings, Mapping):
                raise ValueError(f"{where} must be a mapping of {', '.join(JOINT_KEYS)}")
            bad = [k for k in settings if k not in JOINT_KEYS]
            if bad:
                raise ValueError(
                    f"unknown key(s) {bad} in {where}; allowed: {', '.join(JOINT_KEYS)}"
                )
            changes: dict[str, Any] = {}
            if "source" in settings:
                changes["source"] = _source_index(settings["source"], where)
            for name in JOINT_KEYS[1:]:
                if name in settings:
                    changes[name] = _number(settings[name], f"{where}.{name}")
            joints[j] = replace(joints[j], **changes)
        safe_cfg = config.get("safe_pose_rad")
        safe = None
        if safe_cfg is not None:
            safe = np.zeros(N_LEAP_JOINTS)
            if isinstance(safe_cfg, Mapping):
                for key, value in safe_cfg.items():
                    j = _leap_index(key)
                    safe[j] = _number(value, f"safe_pose_rad.{LEAP_JOINT_NAMES[j]}")
            else:
                values = list(safe_cfg)
                if len(values) != N_LEAP_JOINTS:
                    raise ValueError(
                        f"safe_pose_rad needs {N_LEAP_JOINTS} values, got {len(values)}"
                    )
                for j, value in enumerate(values):
                    safe[j] = _number(value, f"safe_pose_rad[{j}]")
        return cls(joints, safe)

    def to_dict(self) -> dict[str, Any]:
        """The mapping as a plain dict that :meth:`from_dict` reads back."""
        return {
            "joints": {
                LEAP_JOINT_NAMES[j]: {
                    "source": None if jm.source is None else JOINT_NAMES[jm.source],
                    "scale": jm.scale,
                    "offset_rad": jm.offset_rad,
                    "min_rad": jm.min_rad,
                    "max_rad": jm.max_rad,
                }
                for j, jm in enumerate(self.joints)
            },
            "safe_pose_rad": [float(v) for v in self.safe_pose_flex_rad],
        }

    def calibrated(self, open_hand_deg: np.ndarray) -> LeapMapping:
        """A copy whose offsets map the given human pose exactly to the LEAP's flat hand.

        For every joint with a source, ``offset_rad = -scale * radians(open_hand_deg[source])``;
        constant joints, scales, limits and the safe pose are kept.

        Parameters
        ----------
        open_hand_deg : ndarray, shape (15,)
            The human angles of a relaxed open hand (e.g. a median over a calibration pose).
        """
        a = np.asarray(open_hand_deg, dtype=np.float64)
        if a.shape != (N_JOINTS,) or not np.isfinite(a).all():
            raise ValueError(f"open_hand_deg must be 15 finite angles, got shape {a.shape}")
        joints = tuple(
            jm
            if jm.source is None
            else replace(jm, offset_rad=-jm.scale * math.radians(float(a[jm.source])))
            for jm in self.joints
        )
        return LeapMapping(joints, self.safe_pose_flex_rad.copy())

    # ------------------------------------------------------------------ mapping

    def flexion_rad(self, angles_deg: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Clipped LEAP flexion relative to flat (0 = flat, positive closes).

        Parameters
        ----------
        angles_deg : ndarray, shape (15,)
            Human interior joint angles in degrees.
        out : ndarray of float64, shape (16,), optional

        Returns
        -------
        flexion : ndarray of float64, shape (16,)
        """
        a = np.asarray(angles_deg, dtype=np.float64)
        if a.shape != (N_JOINTS,):
            raise ValueError(f"angles_deg must have shape ({N_JOINTS},), got {a.shape}")
        if out is None:
            out = np.empty(N_LEAP_JOINTS, dtype=np.float64)
        np.take(a, self._src, out=out)
        np.multiply(out, math.pi / 180.0, out=out)
        np.multiply(out, self._scale, out=out)
        np.add(out, self._offset, out=out)
        np.clip(out, self._min, self._max, out=out)
        return out

    def to_leap_rad(self, angles_deg: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """LEAP joint positions in radians (pi = flat), ndarray of float64, shape (16,)."""
        out = self.flexion_rad(angles_deg, out)
        np.add(out, FLAT_RAD, out=out)
        return out

    def to_counts(self, angles_deg: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Dynamixel goal positions (2048 = flat), ndarray of int64, shape (16,)."""
        self.to_leap_rad(angles_deg, out=self._work)
        return radians_to_counts(self._work, out)

    def safe_pose_leap_rad(self) -> np.ndarray:
        """The safe pose in LEAP radians (pi = flat), ndarray of float64, shape (16,)."""
        return self.safe_pose_flex_rad + FLAT_RAD

    def safe_pose_counts(self) -> np.ndarray:
        """The safe pose as Dynamixel goal positions, ndarray of int64, shape (16,)."""
        return radians_to_counts(self.safe_pose_leap_rad())
