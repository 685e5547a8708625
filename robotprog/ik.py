"""Inverse kinematics for 5-axis flank paths on 6-axis robots.

A CL pose fixes the tool tip and the tool axis; the rotation phi about the axis is free.
:func:`solve_path` picks phi along the path by dynamic programming over a phi grid at
stations spaced along the path (cost: closeness to joint limits and to singularities, or
compliance along the surface normal, plus a smoothness penalty on phi and the joints),
interpolates phi(s) smoothly, and solves every pose by damped Newton steps on Pinocchio's
SE(3) log error, warm-started from the previous pose, so that no configuration flips.

Units: mm and rad at this module's boundary (Pinocchio works in m inside).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
from scipy.interpolate import PchipInterpolator
from scipy.spatial.transform import Rotation

from robotprog.cell import Cell, tool_poses
from robotprog.robot import Robot

__all__ = [
    "JOINT_LIMIT",
    "NEAR_SINGULAR",
    "SINGULAR",
    "UNREACHABLE",
    "IKError",
    "PathIK",
    "check_part_in_reach",
    "ik",
    "load_cell_for_part",
    "pose_metrics",
    "same_configuration",
    "solve_path",
]

UNREACHABLE, JOINT_LIMIT, SINGULAR, NEAR_SINGULAR = 1, 2, 4, 8
_STATUS_NAMES = {
    UNREACHABLE: "unreachable",
    JOINT_LIMIT: "joint limit",
    SINGULAR: "singular",
    NEAR_SINGULAR: "near-singular",
}


class IKError(ValueError):
    """A path cannot be made feasible; names the failing CL indices and why."""


def ik(
    robot: Robot,
    T_base_flange: np.ndarray,
    q0: np.ndarray,
    *,
    tol_pos: float = 1e-7,
    tol_rot: float = 1e-10,
    max_iter: int = 60,
) -> tuple[np.ndarray, bool, int]:
    """Joint angles (rad) putting the flange at T_base_flange (4, 4, mm), from q0.

    Damped Newton on the local SE(3) log error with the frame Jacobian; stops when the
    position error is below tol_pos mm and the rotation error below tol_rot rad. Returns
    (q, converged, iterations). Joint limits are not enforced here (the caller checks).
    """
    model, fid = robot.model, robot.flange_frame
    data = robot.data
    target = pin.SE3(T_base_flange[:3, :3], T_base_flange[:3, 3] / 1000.0)
    q = np.array(q0, dtype=float)
    eye = np.eye(model.nv)
    for it in range(max_iter):
        pin.framesForwardKinematics(model, data, q)
        err_M = data.oMf[fid].actInv(target)
        err = pin.log6(err_M).vector
        # |v| as math.sqrt(v . v): what np.linalg.norm computes, without its overhead (this
        # loop runs thousands of times per path).
        v, w = err[:3], err[3:]
        if math.sqrt(v @ v) * 1000 < tol_pos and math.sqrt(w @ w) < tol_rot:
            return q, True, it
        J = pin.computeFrameJacobian(model, data, q, fid, pin.ReferenceFrame.LOCAL)
        J = pin.Jlog6(err_M) @ J
        lam = 1e-12 + 1e-4 * min(1.0, float(err @ err))
        dq = np.linalg.solve(J.T @ J + lam * eye, J.T @ err)
        step = np.max(np.abs(dq))
        q = q + dq * (min(1.0, 0.5 / step) if step > 0 else 1.0)
    pin.framesForwardKinematics(model, data, q)
    err = pin.log6(data.oMf[fid].actInv(target)).vector
    ok = np.linalg.norm(err[:3]) * 1000 < tol_pos and np.linalg.norm(err[3:]) < tol_rot
    return q, bool(ok), max_iter


def pose_metrics(robot: Robot, q: np.ndarray, normal_base: np.ndarray | None = None) -> dict:
    """Joint-limit margin (smallest distance to a limit as a fraction of the half range),
    manipulability sqrt(det(Jv Jv^T)) of the position Jacobian (mm^3), condition number of
    the Jacobian scaled by a characteristic length, and the stiffness (N/mm) along
    ``normal_base`` from the joint stiffness (NaN when unknown)."""
    J = robot.jacobian(q)  # (6, n): mm/rad and rad/rad
    half = (robot.upper - robot.lower) / 2
    mid = (robot.upper + robot.lower) / 2
    margin = float(np.min(1 - np.abs(q - mid) / half))
    Jv = J[:3]
    manip = float(np.sqrt(max(np.linalg.det(Jv @ Jv.T), 0.0)))
    length = 1000.0  # mm per rad, so rotations and translations weigh alike
    Js = np.vstack([J[:3] / length, J[3:]])
    sv = np.linalg.svd(Js, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    stiff = float("nan")
    if normal_base is not None and np.all(np.isfinite(robot.stiffness)):
        C = Jv @ np.diag(1.0 / robot.stiffness) @ Jv.T  # mm/N (mm/rad * rad/Nm * mm/rad/1000)
        C = C / 1000.0
        stiff = float(1.0 / (normal_base @ C @ normal_base))
    return {"margin": margin, "manipulability": manip, "condition": cond, "stiffness": stiff}


@dataclass(frozen=True, eq=False)
class PathIK:
    """Joint solution of a CL path: q (k, n) rad, phi (k,) rad, status (k,) bit mask,
    margin, condition (k,), stiffness (k,) N/mm along the surface normal (NaN if unknown),
    position and rotation errors of FK(q) against the targets (k,) in mm and rad."""

    q: np.ndarray
    phi: np.ndarray
    status: np.ndarray
    margin: np.ndarray
    condition: np.ndarray
    stiffness: np.ndarray
    pos_error: np.ndarray
    rot_error: np.ndarray

    @property
    def feasible(self) -> bool:
        return bool(np.all((self.status & (UNREACHABLE | JOINT_LIMIT | SINGULAR)) == 0))

    def problems(self) -> dict[str, list[int]]:
        """CL indices per status bit that is set."""
        return {
            name: np.flatnonzero(self.status & bit).tolist()
            for bit, name in _STATUS_NAMES.items()
            if np.any(self.status & bit)
        }


def _seeds(robot: Robot, rng: np.random.Generator, n: int) -> np.ndarray:
    mid = (robot.upper + robot.lower) / 2
    span = np.minimum(robot.upper - robot.lower, 2 * np.pi)
    return mid + (rng.random((n, robot.nq)) - 0.5) * span * 0.8


def _station_cost(robot: Robot, q: np.ndarray, objective: str, normal: np.ndarray) -> float:
    m = pose_metrics(robot, q, normal)
    if m["margin"] <= 0:
        return np.inf
    if objective == "stiffness":
        return 1.0 / m["stiffness"] + 0.01 / m["margin"]
    return 1.0 / m["margin"] + 0.1 * np.log(m["condition"])


def _station_costs(robot: Robot, Q: np.ndarray, objective: str, normal: np.ndarray) -> np.ndarray:
    """:func:`_station_cost` of every row of Q : (k, n), the same numbers; the clearance
    objective batched (margins, and the condition numbers by one stacked SVD), since a
    path's search scores thousands of solutions."""
    if objective == "stiffness" or len(Q) == 0:
        return np.array([_station_cost(robot, q, objective, normal) for q in Q], float)
    half = (robot.upper - robot.lower) / 2
    mid = (robot.upper + robot.lower) / 2
    margin = np.min(1 - np.abs(Q - mid) / half, axis=1)
    J = np.array([robot.jacobian(q) for q in Q])  # (k, 6, n)
    sv = np.linalg.svd(np.concatenate([J[:, :3] / 1000.0, J[:, 3:]], axis=1), compute_uv=False)
    with np.errstate(divide="ignore"):
        cond = np.where(sv[:, -1] > 0, sv[:, 0] / sv[:, -1], np.inf)
        out = 1.0 / margin + 0.1 * np.log(cond)
    return np.where(margin <= 0, np.inf, out)


def _diagnose(cell, tips, axes, stations, cost, phis, rng) -> str:
    """Why no chain of orientations exists: stations that no orientation reaches within
    the joint limits (tried from many starts), and stations that are reachable only with a
    configuration flip from the previous one."""
    robot = cell.robot
    dead = [a for a in range(len(stations)) if not np.isfinite(cost[a]).any()]
    unreachable, flip = [], []
    for a in dead:
        idx = stations[a]
        T = cell.flange_targets(tool_poses(tips[[idx] * len(phis)], axes[[idx] * len(phis)], phis))
        found = False
        for p in range(0, len(phis), 3):
            for q0 in _seeds(robot, rng, 8):
                q, ok, _ = ik(robot, T[p], q0, tol_pos=1e-4, tol_rot=1e-7)
                if ok and pose_metrics(robot, q)["margin"] > 0:
                    found = True
                    break
            if found:
                break
        (flip if found else unreachable).append(int(idx))
    parts = []
    if unreachable:
        parts.append(
            f"CL indices {unreachable} are unreachable within the joint limits in any "
            "orientation about the tool axis"
        )
    if flip:
        parts.append(
            f"CL indices {flip} are reachable only after a configuration flip "
            "(a jump of a joint by more than 0.5 rad)"
        )
    return "no feasible tool orientation along the path: " + (
        "; ".join(parts) or "the last station has no solution"
    )


def _reach(robot: Robot) -> float:
    """An upper bound of the flange's distance from the robot base, mm: the sum of the
    joint placements' lengths and the flange frame's offset (triangle inequality)."""
    m = robot.model
    offsets = [m.jointPlacements[j].translation for j in range(1, m.njoints)]
    offsets.append(m.frames[robot.flange_frame].placement.translation)
    return 1000.0 * float(sum(np.linalg.norm(x) for x in offsets))


def _check_reach(cell: Cell, tips: np.ndarray, axes: np.ndarray, n_phi: int = 12) -> None:
    """IKError, before any IK, when a CL pose puts the flange beyond the arm's reach for
    every rotation about the tool axis (the part or the tool placed far off, a path in
    other units): the solver would only grind and overflow there."""
    phis = np.linspace(-np.pi, np.pi, n_phi, endpoint=False)
    k = len(tips)
    with np.errstate(over="ignore", invalid="ignore"):  # absurd placements: inf, refused
        T = cell.flange_targets(
            tool_poses(
                np.repeat(tips, n_phi, axis=0), np.repeat(axes, n_phi, axis=0), np.tile(phis, k)
            )
        )
        dist = np.linalg.norm(T[:, :3, 3], axis=1).reshape(k, n_phi).min(axis=1)
    limit = 1.05 * _reach(cell.robot) + 50.0  # margin for the rotations between the samples
    far = np.flatnonzero(~(dist <= limit))  # NaN too
    if far.size:
        i = int(far[np.argmax(dist[far])])
        shown = f"{far[:20].tolist()}"[:-1] + (", ...]" if far.size > 20 else "]")
        raise IKError(
            f"the path is out of the robot's reach: CL indices {shown} ({far.size} of {k} "
            f"poses) put the flange up to {dist[i]:.4g} mm from the robot base (CL pose {i}), "
            f"the arm reaches at most {limit - 50.0:.0f} mm (check the cell's [part] and "
            "[tool] placements)"
        )


def check_part_in_reach(cell: Cell, part) -> None:
    """IKError at once when no point of ``part``'s stock box (a :class:`cam.part.Part`) can
    meet the tool: with the spindle on the flange, the box's nearest point lies farther from
    the robot base than the arm's reach plus the tool's offset; with the part in the
    gripper, the fixed spindle lies farther than the reach plus the box's farthest corner.
    A cheap bound, checked before any planning; :func:`solve_path` checks every pose."""
    lo, hi = np.asarray(part.stock.min, float), np.asarray(part.stock.max, float)
    limit = 1.05 * _reach(cell.robot) + 50.0
    T_base_world = np.linalg.inv(cell.T_world_base)
    with np.errstate(over="ignore", invalid="ignore"):
        if cell.setup == "robot_holds_spindle":
            # The base origin in the part frame, and the box's point nearest to it.
            o = (np.linalg.inv(T_base_world @ cell.T_part) @ [0.0, 0.0, 0.0, 1.0])[:3]
            gap = float(np.linalg.norm(o - np.clip(o, lo, hi)))
            dist = gap - float(np.linalg.norm(cell.T_tool[:3, 3]))
        else:
            corners = np.array([[*c, 1.0] for c in itertools.product(*zip(lo, hi, strict=True))])
            spread = float(np.linalg.norm((corners @ cell.T_part.T)[:, :3], axis=1).max())
            dist = float(np.linalg.norm((T_base_world @ cell.T_tool)[:3, 3])) - spread
    if not dist <= limit:  # NaN too
        where = "part" if cell.setup == "robot_holds_spindle" else "tool"
        raise IKError(
            f"the part is out of the robot's reach: the flange would be at least {dist:.4g} mm "
            f"from the robot base, the arm reaches at most {limit - 50.0:.0f} mm (check the "
            f"cell's [{where}] placement)"
        )


def load_cell_for_part(path, part) -> Cell:
    """:func:`robotprog.cell.load_cell`, then :func:`check_part_in_reach` for ``part``: a
    part out of the arm's reach is an InputFileError naming the cell file, before any work."""
    from cam.errors import InputFileError, line_of_key
    from robotprog.cell import load_cell

    cell = load_cell(path)
    try:
        check_part_in_reach(cell, part)
    except IKError as exc:
        field = "part" if cell.setup == "robot_holds_spindle" else "tool"
        text = Path(path).read_text(encoding="utf-8")
        raise InputFileError(path, field, str(exc), line_of_key(text, field, "xyz")) from None
    return cell


def solve_path(
    cell: Cell,
    tips: np.ndarray,
    axes: np.ndarray,
    normals: np.ndarray | None = None,
    *,
    objective: str = "clearance",
    phi_steps: int = 36,
    station_spacing: float = 5.0,
    near_singular: float = 1e3,
    seed: int = 0,
    phi: np.ndarray | None = None,
    q0: np.ndarray | None = None,
) -> PathIK:
    """Joint angles along a CL path (tips, axes : (k, 3) in the part frame, mm).

    objective : "clearance" (keep off joint limits and singularities) or "stiffness" (stiff
    along the surface ``normals`` : (k, 3), part frame; needs joint stiffness). ``phi`` :
    (k,) rad fixes the rotation about the tool axis instead (no search), and ``q0`` : (n,)
    starts the first pose: together they keep the arm in a reference path's configuration
    (a compensated path must be cut the way the measured one was). Raises IKError naming
    the CL indices that stay unreachable or beyond a joint limit.
    """
    if objective not in ("clearance", "stiffness"):
        raise ValueError(f"objective must be 'clearance' or 'stiffness', got {objective!r}")
    robot = cell.robot
    if objective == "stiffness" and (normals is None or not np.all(np.isfinite(robot.stiffness))):
        raise IKError(
            "the stiffness objective needs the surface normals and a stiffness_nm_per_rad for "
            f"every joint of the robot ({robot.source or robot.name} gives "
            f"{int(np.isfinite(robot.stiffness).sum())} of {robot.nq})"
        )
    tips, axes = np.asarray(tips, float), np.asarray(axes, float)
    k = len(tips)
    _check_reach(cell, tips, axes)
    R_base_part = (np.linalg.inv(cell.T_world_base) @ cell.T_part)[:3, :3]
    nrm = None if normals is None else np.asarray(normals, float) @ R_base_part.T
    if phi is not None:
        phi = np.asarray(phi, float)
        if phi.shape != (k,):
            raise ValueError(f"phi needs one angle per CL pose ({k}), got shape {phi.shape}")
        start = np.asarray(q0, float) if q0 is not None else np.zeros(robot.nq)
        return _solve_poses(cell, tips, axes, phi, start, nrm, near_singular)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(tips, axis=0), axis=1))])
    n_st = max(int(np.ceil(s[-1] / station_spacing)), 1) + 1
    stations = np.unique(np.searchsorted(s, np.linspace(0, s[-1], n_st)).clip(0, k - 1))
    phis = np.linspace(-np.pi, np.pi, phi_steps, endpoint=False)
    rng = np.random.default_rng(seed)

    # Station 0: every phi from many seeds; later stations: continue from the previous.
    cost = np.full((len(stations), phi_steps), np.inf)
    qs = np.full((len(stations), phi_steps, robot.nq), np.nan)
    back = np.zeros((len(stations), phi_steps), dtype=int)
    for a, idx in enumerate(stations):
        T = cell.flange_targets(tool_poses(tips[[idx] * phi_steps], axes[[idx] * phi_steps], phis))
        normal = None if nrm is None else nrm[idx]
        found, from_phi = [], []  # the converged solutions at this station, and their phi
        for p in range(phi_steps):
            if a == 0:
                starts = list(_seeds(robot, rng, 12))
            else:
                # Warm starts: the same phi and its neighbours at the previous station.
                cand = [p, (p - 1) % phi_steps, (p + 1) % phi_steps]
                starts = [qs[a - 1, c] for c in cand if np.isfinite(cost[a - 1, c])]
            for q0 in starts:
                q, ok, _ = ik(robot, T[p], q0, tol_pos=1e-4, tol_rot=1e-7)
                if ok:
                    found.append(q)
                    from_phi.append(p)
        costs = _station_costs(robot, np.array(found).reshape(-1, robot.nq), objective, normal)
        for p in range(phi_steps):
            mine = np.flatnonzero(np.array(from_phi, dtype=int) == p)
            # The cheapest of this phi's solutions, the first on a tie; none below inf: none.
            if mine.size == 0 or not np.isfinite(costs[mine].min()):
                continue
            pick = mine[int(np.argmin(costs[mine]))]
            best = (costs[pick], found[pick])
            qs[a, p] = best[1]
            if a == 0:
                cost[a, p] = best[0]
                continue
            # Transition: phi change and joint motion from each previous phi.
            prev = np.flatnonzero(np.isfinite(cost[a - 1]))
            if prev.size == 0:
                continue
            dphi = np.angle(np.exp(1j * (phis[p] - phis[prev])))
            dq = np.abs(qs[a - 1, prev] - best[1]).max(axis=1)
            trans = cost[a - 1, prev] + 2.0 * dphi**2 + 5.0 * dq**2
            trans[dq > 0.5] = np.inf  # a configuration flip, not a continuation
            j = int(np.argmin(trans))
            cost[a, p] = best[0] + trans[j]
            back[a, p] = prev[j]
    last = int(np.argmin(cost[-1]))
    if not np.isfinite(cost[-1, last]):
        raise IKError(_diagnose(cell, tips, axes, stations, cost, phis, rng))
    chain = [last]
    for a in range(len(stations) - 1, 0, -1):
        chain.append(back[a, chain[-1]])
    chain = chain[::-1]
    phi_st = np.unwrap(phis[chain])
    phi = PchipInterpolator(s[stations], phi_st)(s) if len(stations) > 1 else np.full(k, phi_st[0])
    return _solve_poses(cell, tips, axes, phi, qs[0, chain[0]], nrm, near_singular)


def _solve_poses(cell, tips, axes, phi, start, nrm, near_singular) -> PathIK:
    """Every pose at the given phi, warm-started from its predecessor (the first from
    ``start``); metrics, status and the feasibility check."""
    robot, k = cell.robot, len(tips)
    T_all = cell.flange_targets(tool_poses(tips, axes, phi))
    q = np.zeros((k, robot.nq))
    status = np.zeros(k, dtype=np.int8)
    prev_q = start
    for i in range(k):
        qi, ok, _ = ik(robot, T_all[i], prev_q)
        if not ok:
            status[i] |= UNREACHABLE
        q[i] = qi
        prev_q = qi
    metrics = [pose_metrics(robot, qi, None if nrm is None else nrm[i]) for i, qi in enumerate(q)]
    margin = np.array([m["margin"] for m in metrics])
    cond = np.array([m["condition"] for m in metrics])
    stiff = np.array([m["stiffness"] for m in metrics])
    status[margin <= 0] |= JOINT_LIMIT
    status[cond > 1e6] |= SINGULAR
    status[(cond > near_singular) & (cond <= 1e6)] |= NEAR_SINGULAR
    T_got = robot.fk_many(q)
    pos_err = np.linalg.norm(T_got[:, :3, 3] - T_all[:, :3, 3], axis=1)
    R_rel = np.einsum("kji,kjl->kil", T_got[:, :3, :3], T_all[:, :3, :3])
    rot_err = Rotation.from_matrix(R_rel).magnitude()
    result = PathIK(q, phi, status, margin, cond, stiff, pos_err, rot_err)
    if not result.feasible:
        raise IKError(
            "the path is not feasible: "
            + "; ".join(
                f"{name} at CL indices {idx[:20]}{' ...' if len(idx) > 20 else ''}"
                for name, idx in result.problems().items()
                if name != "near-singular"
            )
        )
    return result


def same_configuration(ref_cl, ref_ik: PathIK, cl) -> tuple[np.ndarray, np.ndarray]:
    """(phi (k,) rad, q0 (n,) rad) for the CL poses ``cl`` (k poses) that keep the arm as it
    was on the reference path ``ref_cl`` solved as ``ref_ik``: its rotation about the tool
    axis at the same fraction of the path length, and its first joint angles as the start.
    A compensated path moves the tool by tenths of a millimetre; cut in another
    configuration, the robot's repeatable errors would change and the compensation would
    no longer fit them."""

    def frac(c):
        return c.s / max(float(c.s[-1]), 1e-12)

    phi = np.interp(frac(cl), frac(ref_cl), np.unwrap(ref_ik.phi))
    return phi, ref_ik.q[0]
