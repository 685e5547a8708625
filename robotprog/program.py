"""RobotProgram: the one representation of a robot program in robomill.

A joint reference trajectory sampled at the controller's interpolation cycle, with its time
stamps, feed, cell (robot, base, part and tool frames) and the CL path it came from.
Execution simulation, ILC, tracker correction and compensation all work on it; every
operation returns a new program (the object is immutable). Units: s, rad, mm.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.spatial.transform import Rotation

from cam import se3
from cam.cl import CutterLocations
from cam.memo import memoized
from robotprog.cell import Cell, tool_poses
from robotprog.ik import PathIK, ik, same_configuration, solve_path

__all__ = [
    "NOMINAL_CHECK_GRID",
    "RobotProgram",
    "build_program",
    "nominal_program",
    "path_program",
    "program_like",
]

# The nominal tool path every program of a part starts from is planned with envelope checks
# on this (n_u, n_v) grid: the check only reports, a coarse one keeps the planning quick.
NOMINAL_CHECK_GRID = (40, 8)


def _readonly(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class RobotProgram:
    """t : (N,) s at the controller cycle; q : (N, n) joint reference, rad; feed : (N,) mm/s;
    cl_index : (N,) fractional index into ``cl`` of every sample."""

    t: np.ndarray
    q: np.ndarray
    feed: np.ndarray
    cl_index: np.ndarray
    cell: Cell
    cl: CutterLocations | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        for name in ("t", "q", "feed", "cl_index"):
            object.__setattr__(self, name, _readonly(getattr(self, name)))
        if self.q.ndim != 2 or self.q.shape[0] != self.t.size:
            raise ValueError("q must be (N, n) with one row per time stamp")

    def __len__(self) -> int:
        return self.t.size

    @property
    def cycle(self) -> float:
        return self.cell.cycle

    @property
    def robot(self):
        return self.cell.robot

    @cached_property
    def qd(self) -> np.ndarray:
        """Joint velocities (N, n), rad/s, by second-order finite differences."""
        return (
            np.gradient(self.q, self.t, axis=0, edge_order=2)
            if len(self) > 2
            else np.zeros_like(self.q)
        )

    @cached_property
    def qdd(self) -> np.ndarray:
        """Joint accelerations (N, n), rad/s^2."""
        return (
            np.gradient(self.qd, self.t, axis=0, edge_order=2)
            if len(self) > 2
            else np.zeros_like(self.q)
        )

    def limit_report(self) -> dict:
        """Largest |qd| per joint as a fraction of its velocity limit, joints over their
        position or velocity limits (with the first sample index), largest |qdd|."""
        r = self.robot
        vel_ratio = np.abs(self.qd).max(axis=0) / r.velocity
        out_pos = (self.q < r.lower) | (self.q > r.upper)
        over_vel = np.abs(self.qd) > r.velocity
        return {
            "velocity_ratio": vel_ratio.tolist(),
            "max_acceleration_rad_s2": np.abs(self.qdd).max(axis=0).tolist(),
            "position_violations": {
                int(j): int(np.argmax(out_pos[:, j])) for j in range(r.nq) if out_pos[:, j].any()
            },
            "velocity_violations": {
                int(j): int(np.argmax(over_vel[:, j])) for j in range(r.nq) if over_vel[:, j].any()
            },
        }

    def tcp_path(self) -> np.ndarray:
        """Nominal T_part_tool (N, 4, 4) of the joint reference (FK through the cell)."""
        return self.cell.tool_in_part(self.robot.fk_many(self.q))

    def with_joint_correction(self, dq: np.ndarray) -> RobotProgram:
        """A new program with dq : (N, n) rad added to the joint reference."""
        dq = np.asarray(dq, float)
        if dq.shape != self.q.shape:
            raise ValueError(f"joint correction must be {self.q.shape}, got {dq.shape}")
        return RobotProgram(self.t, self.q + dq, self.feed, self.cl_index, self.cell, self.cl)

    def with_cartesian_correction(self, xi: np.ndarray) -> RobotProgram:
        """A new program whose tool poses are moved by the twists xi : (N, 6) (mm, rad) in the
        part frame, T_part_tool <- exp(xi) T_part_tool, solved by IK from the current joints.
        Raises ValueError naming the samples where the corrected pose is not reached."""
        xi = np.asarray(xi, float)
        if xi.shape != (len(self), 6):
            raise ValueError(f"Cartesian correction must be ({len(self)}, 6), got {xi.shape}")
        T = self.tcp_path()
        T_new = se3.exp_se3_many(xi) @ T
        targets = self.cell.flange_targets(T_new)
        q = np.empty_like(self.q)
        bad = []
        for i in range(len(self)):
            q[i], ok, _ = ik(self.robot, targets[i], self.q[i])
            if not ok:
                bad.append(i)
        if bad:
            raise ValueError(f"corrected poses not reached at samples {bad[:20]}")
        return RobotProgram(self.t, q, self.feed, self.cl_index, self.cell, self.cl)

    def resample(self, cycle: float) -> RobotProgram:
        """The same motion at another controller cycle (s), joints interpolated by cubic
        splines in time."""
        from dataclasses import replace

        from scipy.interpolate import CubicSpline

        if cycle <= 0:
            raise ValueError("cycle must be positive")
        t = np.arange(0.0, self.t[-1] + 1e-12, cycle)
        if t[-1] < self.t[-1] - 1e-12:
            t = np.append(t, self.t[-1])
        q = CubicSpline(self.t, self.q, axis=0)(t)
        cell = replace(self.cell, cycle=float(cycle))
        return RobotProgram(
            t,
            q,
            np.interp(t, self.t, self.feed),
            np.interp(t, self.t, self.cl_index),
            cell,
            self.cl,
        )


def _cl_at(cl: CutterLocations, phi: np.ndarray, x: np.ndarray):
    """Tips, axes and phi at fractional CL indices x : (N,), as a controller interpolating
    linearly between CL poses passes them (axis by slerp, phi linearly)."""
    i = np.clip(np.floor(x).astype(int), 0, len(cl) - 2)
    f = (x - i)[:, None]
    tips = cl.tip[i] * (1 - f) + cl.tip[i + 1] * f
    # Slerp of the axis direction: rotate a_i towards a_{i+1} by the fraction f.
    a0, a1 = cl.axis[i], cl.axis[i + 1]
    cross = np.cross(a0, a1)
    ang = np.arctan2(np.linalg.norm(cross, axis=1), np.einsum("ij,ij->i", a0, a1))
    rotvec = np.where(
        np.linalg.norm(cross, axis=1, keepdims=True) > 1e-15,
        cross
        / np.maximum(np.linalg.norm(cross, axis=1, keepdims=True), 1e-300)
        * (ang[:, None] * f),
        0.0,
    )
    axes = Rotation.from_rotvec(rotvec).apply(a0)
    ph = phi[i] * (1 - f[:, 0]) + phi[i + 1] * f[:, 0]
    return tips, axes, ph


def build_program(cell: Cell, cl: CutterLocations, path_ik: PathIK) -> RobotProgram:
    """Sample the CL path at the cell's controller cycle and solve every sample (warm-started
    from the interpolated CL joint solution)."""
    from cam.limits import BYTES_PER_SAMPLE, check_size

    n = cl.t[-1] / cell.cycle + 2
    what = f"a program of {n:.3g} samples ({cl.t[-1]:.3g} s at a {cell.cycle:g} s cycle)"
    check_size(n * BYTES_PER_SAMPLE, what, cell.path, "controller_cycle_s")
    t = np.arange(0.0, cl.t[-1] + 1e-12, cell.cycle)
    if t[-1] < cl.t[-1] - 1e-12:
        t = np.append(t, cl.t[-1])
    x = np.interp(t, cl.t, np.arange(len(cl), dtype=float))
    tips, axes, phi = _cl_at(cl, path_ik.phi, x)
    targets = cell.flange_targets(tool_poses(tips, axes, phi))
    i = np.clip(np.floor(x).astype(int), 0, len(cl) - 2)
    f = (x - i)[:, None]
    q_guess = path_ik.q[i] * (1 - f) + path_ik.q[i + 1] * f
    q = np.empty_like(q_guess)
    bad = []
    for k in range(len(t)):
        q[k], ok, _ = ik(cell.robot, targets[k], q_guess[k])
        if not ok:
            bad.append(k)
    if bad:
        raise ValueError(f"program samples not reached: {bad[:20]}")
    return RobotProgram(t, q, np.interp(t, cl.t, cl.feed), x, cell, cl)


@memoized()
def path_program(cell: Cell, cl: CutterLocations, **ik_options) -> tuple[RobotProgram, PathIK]:
    """The program of CL path ``cl`` in ``cell`` and the path's IK. ``ik_options`` go to
    :func:`robotprog.ik.solve_path` (``normals``, ``objective``, ``phi``, ``q0``). Raises
    :class:`robotprog.ik.IKError` where the cell cannot reach the path, ``ValueError``
    where a program sample is not reached. Memoised (:mod:`cam.memo`)."""
    sol = solve_path(cell, cl.tip, cl.axis, **ik_options)
    return build_program(cell, cl, sol), sol


def program_like(
    cell: Cell, cl: CutterLocations, ref_cl: CutterLocations, ref_ik: PathIK
) -> tuple[RobotProgram, PathIK]:
    """The program of ``cl`` (a compensated path) with the arm as it was on the reference
    path ``ref_cl`` solved as ``ref_ik`` (:func:`robotprog.ik.same_configuration`): the
    robot's repeatable errors that a compensation mirrors belong to that configuration."""
    phi, q0 = same_configuration(ref_cl, ref_ik, cl)
    return path_program(cell, cl, phi=phi, q0=q0)


def nominal_program(part, cell: Cell) -> RobotProgram:
    """The program of ``part``'s nominal tool path in ``cell`` (what a world cuts when no
    program is given). Raises as :func:`path_program`."""
    from cam.plan import plan_tool_path  # the tool-path planner (cvxpy) only when asked

    cl = plan_tool_path(part, check_grid=NOMINAL_CHECK_GRID).cl
    return path_program(cell, cl)[0]
