"""Online laser-tracker correction of a robot program (the real-time pose-control paper).

An outer loop at the controller's interpolation cycle reads a laser tracker and corrects the
joint reference while the program runs, inside the dynamic model's servo simulation
(:func:`robotprog.dynamics.simulate`, argument ``correction``).

The tracker (:class:`PoseTracker`) measures a target on the tool (T-Mac or reflector, at
``T_tcp_target`` on the TCP frame) on the arm side of the gears (y_n):
- ``6dof`` (a T-Mac): position and orientation, 100 Hz by default;
- ``3dof`` (a reflector): position only, 1000 Hz by default.
Noise: the position error's 3-D length has the tracker's MPE, 15 um + 6 um/m of distance,
as its 95 % bound (the model of :mod:`metrology.tracker`: sigma = MPE / 2.7955 per axis);
the T-Mac's orientation error, likewise a 95 % bound on the rotation angle, is 0.01 deg by
default (the order of the T-Mac's specified orientation accuracy; a stated choice, the
paper gives no figure). Every sample is delivered one interpolation cycle after it was
taken (the paper's one cycle of delay); the noise is seeded.

The correction laws (:class:`TrackerCorrection`), per newly delivered sample j, taken a
tracker period dt_j after the previous one:
- ``6dof``: the target and the actual joint angles from inverse kinematics of the target
  and the measured TCP pose, and a per-axis integral controller on their difference,
  u += K_INT dt_j (q_target - q_actual), K_INT about 1 / T_I (the paper: 1 to 6 1/s,
  higher gains ripple; default 4 1/s). The offset u is the joint-reference correction.
- ``3dof``: the reflector's position error integrated, d += K_INT dt_j (p_target -
  p_measured) (base frame, mm), fed back as a Cartesian displacement of the TCP without
  rotation, u = J_tcp(q)^-1 [d, 0] at the current reference. The reflector sits off the
  TCP (100 mm back along the tool axis by default), so an orientation error of the tool
  leaves omega x (p_tcp - p_reflector) at the tip, which this loop cannot see.

Units: mm, rad, s; poses in the robot's base frame; the tracker's placement is known to the
controller (its registration to the base, the paper's T_T_W, is taken as exact). The
reasoning: ``docs/methods/tracking.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from cam import se3
from cam.arrays import readonly
from cam.stats import CHI3_95
from robotprog.dynamics import CycleSignals
from robotprog.ik import ik

__all__ = [
    "DEFAULT_GAIN",
    "MODES",
    "CorrectionLog",
    "PoseTracker",
    "TrackerCorrection",
    "corrected_program",
    "error_summary",
    "pose_errors",
    "tcp_jacobian",
]

MODES = ("3dof", "6dof")
DEFAULT_RATE_HZ = {"6dof": 100.0, "3dof": 1000.0}
DEFAULT_GAIN = 4.0  # K_INT, 1/s: within the paper's 1 to 6 1/s
AXES = ("x", "y", "z", "rx", "ry", "rz")


def _offset_frame(distance: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = -float(distance)
    return T


@dataclass(frozen=True, eq=False)
class PoseTracker:
    """A laser tracker following a target on the tool.

    mode : "6dof" (T-Mac: position and orientation) or "3dof" (reflector: position);
    T_base_tracker : (4, 4) mm, the tracker in the robot's base frame (its distance sets
    the noise); rate_hz : sampling rate (default 100 Hz for 6dof, 1000 Hz for 3dof);
    mpe_const, mpe_per_m : position MPE = mpe_const + mpe_per_m x distance / 1000, mm, a
    95 % bound on the 3-D error; orientation_mpe : rad, a 95 % bound on the rotation
    angle (6dof only); T_tcp_target : (4, 4) mm, the target on the TCP frame (default
    100 mm back from the tip along the tool axis, towards the flange); seed : of the noise.
    """

    mode: str = "6dof"
    T_base_tracker: np.ndarray = field(default_factory=lambda: np.eye(4))
    rate_hz: float | None = None
    mpe_const: float = 0.015
    mpe_per_m: float = 0.006
    orientation_mpe: float = float(np.radians(0.01))
    T_tcp_target: np.ndarray = field(default_factory=lambda: _offset_frame(100.0))
    seed: int = 0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"tracker mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        rate = DEFAULT_RATE_HZ[self.mode] if self.rate_hz is None else float(self.rate_hz)
        if not rate > 0:
            raise ValueError(f"tracker rate must be positive, got {rate} Hz")
        object.__setattr__(self, "rate_hz", rate)
        for name in ("T_base_tracker", "T_tcp_target"):
            T = readonly(getattr(self, name))
            if T.shape != (4, 4):
                raise ValueError(f"{name} must be a 4 x 4 transform")
            object.__setattr__(self, name, T)
        if min(self.mpe_const, self.mpe_per_m, self.orientation_mpe) < 0:
            raise ValueError("MPE figures must not be negative")

    def sigma_position(self, distance: np.ndarray) -> np.ndarray:
        """Standard deviation per axis (mm) of a position at ``distance`` mm."""
        mpe = self.mpe_const + self.mpe_per_m * np.asarray(distance, float) / 1000.0
        return mpe / CHI3_95

    @property
    def sigma_orientation(self) -> float:
        """Standard deviation per axis (rad) of the rotation-vector error (6dof)."""
        return self.orientation_mpe / CHI3_95

    def measure(self, T_base_target: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy measurements (k, 4, 4) of the target poses T_base_target (k, 4, 4) mm:
        position plus isotropic Gaussian noise, orientation (6dof) turned by a Gaussian
        rotation vector; in 3dof mode the rotation is not measured and is NaN."""
        T = np.array(T_base_target, float).reshape(-1, 4, 4)
        p = T[:, :3, 3]
        dist = np.linalg.norm(p - self.T_base_tracker[:3, 3], axis=1)
        T[:, :3, 3] = p + rng.standard_normal(p.shape) * self.sigma_position(dist)[:, None]
        if self.mode == "6dof":
            w = rng.standard_normal(p.shape) * self.sigma_orientation
            T[:, :3, :3] = Rotation.from_rotvec(w).as_matrix() @ T[:, :3, :3]
        else:
            T[:, :3, :3] = np.nan
        return T


@dataclass(frozen=True, eq=False)
class CorrectionLog:
    """What a :class:`TrackerCorrection` did. t : (k,) s, its calls (interpolation cycles);
    offset : (k, n) rad, the joint-reference offset returned at each call (held until the
    next); t_sample : (j,) s, the tracker's samples; delivered : (j,) s, when each reached
    the controller (NaN: not before the run ended); measured : (j, 4, 4) mm, the measured
    target poses (rotation NaN in 3dof); error : (j, 3) mm, target minus measured position
    of the target (the tracker's view of the error, noise included)."""

    t: np.ndarray
    offset: np.ndarray
    t_sample: np.ndarray
    delivered: np.ndarray
    measured: np.ndarray
    error: np.ndarray


def tcp_jacobian(robot, q: np.ndarray, T_flange_tcp: np.ndarray) -> np.ndarray:
    """(6, n) Jacobian of the TCP (T_flange_tcp, mm, on the flange) in the base frame at q
    (n,) rad: rows v (mm/rad) of the TCP's origin, then w (rad/rad)."""
    J = robot.jacobian(q)
    R = robot.fk(q)[:3, :3]
    r = R @ np.asarray(T_flange_tcp, float)[:3, 3]  # flange -> TCP, base frame
    out = J.copy()
    out[:3] -= np.cross(r, J[3:].T).T  # v_tcp = v_flange + w x r
    return out


class TrackerCorrection:
    """The tracker's online correction (:class:`robotprog.dynamics.ReferenceCorrection`):
    called by :func:`~robotprog.dynamics.simulate` every ``cycle`` s. One object per run
    (it holds the integrator, the samples in flight and the noise generator).

    robot : the controller's kinematic model (IK and Jacobian of the correction); T_flange_tcp
    : (4, 4) mm, the TCP on the flange; tracker : :class:`PoseTracker` (its mode selects the
    law); cycle : s, the interpolation cycle; gain : K_INT, 1/s, a scalar or (n,) per axis
    (6dof); target : None (the servo's reference is the target) or (t (N,), q (N, n)), the
    joint trajectory whose poses are the target, when the servo follows another reference
    (a calibration error between them); delay : s, from a sample to its use (default: one
    cycle); arm : the robot whose forward kinematics the tracker sees (default: ``robot``;
    another one when the real arm's kinematics differ from the controller's model)."""

    def __init__(
        self,
        robot,
        T_flange_tcp: np.ndarray,
        tracker: PoseTracker,
        cycle: float,
        gain: float | np.ndarray = DEFAULT_GAIN,
        *,
        target: tuple[np.ndarray, np.ndarray] | None = None,
        delay: float | None = None,
        arm=None,
    ) -> None:
        self.robot = robot
        self.arm = robot if arm is None else arm
        self.T_flange_tcp = np.asarray(T_flange_tcp, float)
        self.tracker = tracker
        self.cycle = float(cycle)
        self.gain = np.asarray(gain, float)
        self.delay = self.cycle if delay is None else float(delay)
        self._target = None if target is None else CubicSpline(*target, axis=0)
        self._rng = np.random.default_rng(tracker.seed)
        self._T_ft_target = self.T_flange_tcp @ tracker.T_tcp_target
        self._T_target_flange = se3.invert(self._T_ft_target)
        n = robot.model.nv
        self._integral = np.zeros(n if tracker.mode == "6dof" else 3)
        self._pending: list[tuple[float, np.ndarray]] = []
        self._tick = -1
        self._t0: float | None = None
        self._last: float | None = None
        self._calls: list[tuple[float, np.ndarray]] = []
        self._samples: list[list] = []  # [t, delivered, measured, error]
        if self.cycle <= 0 or self.delay < 0:
            raise ValueError("cycle must be positive and delay not negative")
        if np.any(self.gain < 0) or self.gain.shape not in ((), (n,)):
            raise ValueError(f"gain must be a non-negative scalar or {n} values per axis")

    # --- the tracker's side ------------------------------------------------------------

    def _q_target(self, t: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
        return q_ref if self._target is None else self._target(t)

    def _sample(self, sig: CycleSignals) -> None:
        """Take the tracker's samples among the servo samples of this cycle: the first
        servo sample of every tracker period."""
        if self._t0 is None:
            self._t0 = float(sig.t[0])
        period = 1.0 / self.tracker.rate_hz
        ticks = np.floor((sig.t - self._t0) / period + 1e-6).astype(int)
        take = np.flatnonzero(np.diff(np.concatenate([[self._tick], ticks])) > 0)
        if take.size == 0:
            return
        self._tick = int(ticks[-1])
        T_arm = self.arm.fk_many(sig.q_link[take]) @ self._T_ft_target
        measured = self.tracker.measure(T_arm, self._rng)
        q_tgt = self._q_target(sig.t[take], sig.q_ref[take])
        for i, j in enumerate(take):
            self._pending.append((float(sig.t[j]), np.atleast_2d(q_tgt)[i]))
            self._samples.append([float(sig.t[j]), np.nan, measured[i], np.full(3, np.nan)])

    # --- the controller's side ---------------------------------------------------------

    def _error(self, index: int, q_target: np.ndarray) -> np.ndarray:
        """The error of one delivered sample: joints (n,) in 6dof, the target's position
        (3,) in 3dof; logs the position error the tracker sees."""
        T_meas = self._samples[index][2]
        T_tgt = self.robot.fk(q_target) @ self._T_ft_target
        self._samples[index][3] = T_tgt[:3, 3] - T_meas[:3, 3]
        if self.tracker.mode == "3dof":
            return T_tgt[:3, 3] - T_meas[:3, 3]
        q_act, ok, _ = ik(self.robot, T_meas @ self._T_target_flange, q_target)
        if not ok:
            raise ValueError(
                f"tracker correction: inverse kinematics of the pose measured at t = "
                f"{self._samples[index][0]:.4f} s did not converge"
            )
        return q_target - q_act

    def __call__(self, sig: CycleSignals) -> np.ndarray:
        self._sample(sig)
        now = float(sig.t[-1])
        first = len(self._samples) - len(self._pending)
        done = 0
        for t_s, q_tgt in self._pending:
            if t_s > now - self.delay + 1e-9:
                break
            e = self._error(first + done, q_tgt)
            dt = 1.0 / self.tracker.rate_hz if self._last is None else t_s - self._last
            gain = self.gain if self.tracker.mode == "6dof" else np.mean(self.gain)
            self._integral = self._integral + gain * dt * e
            self._last = t_s
            self._samples[first + done][1] = now
            done += 1
        del self._pending[:done]
        if self.tracker.mode == "6dof":
            u = self._integral.copy()
        else:
            q_now = self._q_target(sig.t[-1:], sig.q_ref[-1:])[-1]
            J = tcp_jacobian(self.robot, q_now, self.T_flange_tcp)
            u = np.linalg.lstsq(J, np.concatenate([self._integral, np.zeros(3)]), rcond=None)[0]
        self._calls.append((now, u))
        return u

    def log(self) -> CorrectionLog:
        """The calls and samples so far (:class:`CorrectionLog`)."""
        n = self.robot.model.nv
        s = self._samples
        return CorrectionLog(
            readonly([c[0] for c in self._calls]),
            readonly(np.array([c[1] for c in self._calls]).reshape(-1, n)),
            readonly([x[0] for x in s]),
            readonly([x[1] for x in s]),
            readonly(np.array([x[2] for x in s]).reshape(-1, 4, 4)),
            readonly(np.array([x[3] for x in s]).reshape(-1, 3)),
        )


# --- results -------------------------------------------------------------------------


def pose_errors(T_actual: np.ndarray, T_target: np.ndarray) -> np.ndarray:
    """(K, 6) actual minus target: position (mm) and the rotation vector of R_actual
    R_target^T (rad), base frame, for poses (K, 4, 4) mm."""
    Ta, Tt = np.asarray(T_actual, float), np.asarray(T_target, float)
    dR = Ta[:, :3, :3] @ np.transpose(Tt[:, :3, :3], (0, 2, 1))
    return np.hstack([Ta[:, :3, 3] - Tt[:, :3, 3], Rotation.from_matrix(dR).as_rotvec()])


def error_summary(t: np.ndarray, errors: np.ndarray, settle: float = 0.0) -> dict:
    """RMS and max per axis (x, y, z mm; rx, ry, rz mrad) and of the position's length,
    and its mean, of pose errors (K, 6) at times t (K,) s from t[0] + ``settle`` on."""
    t, e = np.asarray(t, float), np.asarray(errors, float)
    w = e[t >= t[0] + settle - 1e-12]
    if not len(w):
        raise ValueError(f"no samples after the settling time {settle} s")
    w = w * np.array([1, 1, 1, 1e3, 1e3, 1e3])
    d = np.linalg.norm(w[:, :3], axis=1)
    out = {
        "samples": len(w),
        "from_s": float(t[0] + settle),
        "position_mean_mm": float(d.mean()),
        "position_rms_mm": float(np.sqrt(np.mean(d**2))),
        "position_max_mm": float(d.max()),
    }
    for i, a in enumerate(AXES):
        unit = "mm" if i < 3 else "mrad"
        out[f"{a}_rms_{unit}"] = float(np.sqrt(np.mean(w[:, i] ** 2)))
        out[f"{a}_max_{unit}"] = float(np.abs(w[:, i]).max())
    return out


def corrected_program(program, log: CorrectionLog):
    """The program with the online correction's offsets as they were commanded: at each
    program sample the offset in force there (the last call at or before it), as a
    :class:`~robotprog.program.RobotProgram` (what a controller would replay)."""
    i = np.searchsorted(log.t, program.t + 1e-9, side="right") - 1
    if np.any(i < 0):
        raise ValueError("the correction log starts after the program")
    return program.with_joint_correction(log.offset[i])
