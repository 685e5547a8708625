"""Dynamic execution of robot programs and identification experiments on the dynamic model.

:func:`execute_dynamic` puts the model behind :func:`robotprog.execution.execute` (the same
effects, the same deflection/engagement coupling, tool poses in the part frame for the cut
simulation); :func:`excite` runs an identification experiment. Units: rad, s; poses in mm;
wrenches as force (N) and moment (N mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robotprog.dynamics.drives import DriveParams, drive_params
from robotprog.dynamics.run import DynamicRun, WrenchInput, simulate
from robotprog.execution import Execution, ExecutionContext, execute

__all__ = ["DynamicExecution", "excite", "execute_dynamic", "part_wrench_to_tcp", "tcp_frame"]


def excite(
    robot,
    q0: np.ndarray,
    signal: np.ndarray,
    dt: float,
    params: DriveParams,
    *,
    wrench: WrenchInput = None,
    T_flange_tcp: np.ndarray | None = None,
) -> DynamicRun:
    """An identification experiment: the reference q0 + signal, signal (N, n) rad an
    additive joint excitation (chirp, multisine, ...) sampled every dt s from t = 0, q0 (n,)
    the configuration it is applied around (or (N, n), a trajectory). The run starts at
    equilibrium with the reference's initial position and velocity; its outputs (resolver,
    arm side, TCP poses, wrist wrench, motor torques) are per servo sample."""
    signal = np.asarray(signal, float)
    if signal.ndim != 2 or signal.shape[1] != robot.model.nv:
        raise ValueError(f"signal must be (N, {robot.model.nv}), got {signal.shape}")
    t = dt * np.arange(len(signal))
    q_ref = np.broadcast_to(np.asarray(q0, float), signal.shape) + signal
    return simulate(robot, t, q_ref, params, wrench=wrench, T_flange_tcp=T_flange_tcp)


def tcp_frame(cell) -> np.ndarray:
    """T_flange_tcp (4, 4) mm of a cell: the tool tip on the flange when the robot holds the
    spindle, the part frame when it holds the part (what the tracker follows)."""
    return np.asarray(cell.T_tool if cell.setup == "robot_holds_spindle" else cell.T_part)


def part_wrench_to_tcp(cell, q: np.ndarray, T_part_tool: np.ndarray, W: np.ndarray):
    """The process wrench W (N, 6) on the tool at its tip, part frame (N, N mm), as the
    wrench on the robot at its TCP (:func:`tcp_frame`) in base-frame components, (N, 6),
    at joint angles q (N, n). With the robot holding the spindle the wrench acts at the
    tool tip as it is; with the robot holding the part its reaction -W acts on the part at
    the contact point T_part_tool[:, :3, 3], moved to the part frame's origin (M + p x F)."""
    W = np.asarray(W, float)
    T_base_world = np.linalg.inv(cell.T_world_base)
    if cell.setup == "robot_holds_spindle":
        R = np.broadcast_to((T_base_world @ cell.T_part)[:3, :3], (len(W), 3, 3))
        F, M = W[:, :3], W[:, 3:]
    else:
        R = (cell.robot.fk_many(q) @ cell.T_part)[:, :3, :3]  # part -> base, moving
        p = np.asarray(T_part_tool)[:, :3, 3]
        F, M = -W[:, :3], -(W[:, 3:] + np.cross(p, W[:, :3]))
    return np.hstack([np.einsum("kij,kj->ki", R, F), np.einsum("kij,kj->ki", R, M)])


@dataclass(frozen=True, eq=False)
class DynamicExecution(Execution):
    """An :class:`~robotprog.execution.Execution` by the dynamic model: T_part_tool (N, 4,
    4) at the program's samples, radius, wrench (the process wrench, part frame at the tip),
    context, iterations and converged as there, and ``run``, the last dynamic run (servo
    rate: resolver and arm signals, wrist force/torque)."""

    run: DynamicRun


class _GivenWrench:
    """A wrench series given by the caller, as a cutting-force stage of :func:`execute`."""

    stage = "cutting_force"

    def __init__(self, W: np.ndarray) -> None:
        self.W = W

    def apply(self, ctx) -> np.ndarray:
        return self.W


def execute_dynamic(
    program,
    part=None,
    effects=(),
    *,
    wrench: np.ndarray | None = None,
    params: DriveParams | None = None,
    iterations: int = 15,
    tol: float = 1e-5,
) -> DynamicExecution:
    """Execute ``program`` on the dynamic model: the tool poses T_part_tool (N, 4, 4) the
    arm really takes at the program's samples, in the form the quasi-static
    :func:`~robotprog.execution.execute` gives them to the cut simulation.

    With a part, this is ``execute`` with the dynamic arm behind it: the cutting-force
    effects give the wrench (plus ``wrench``, (N, 6) part frame at the tool tip, if given),
    the deflection/engagement coupling iterates (each iteration a dynamic run; ``tol`` mm
    on the radial depth), tool-pose effects compose on the arm's poses, tool-geometry
    effects give the radius. The arm's compliance is the model's own: a JointCompliance
    effect would count it twice and is refused. Without a part the program runs once under
    ``wrench`` (zero if None); radius is NaN (no cutter known) and effects are refused.
    ``params`` default to :func:`drive_params` of the cell's robot."""
    cell = program.cell
    robot = cell.robot
    p = drive_params(robot) if params is None else params
    T_ft = tcp_frame(cell)
    if any(type(e).__name__ == "JointCompliance" for e in effects):
        raise ValueError(
            "the dynamic model has its own joint compliance: leave out JointCompliance"
        )
    if wrench is not None and np.shape(wrench) != (len(program), 6):
        raise ValueError(f"wrench must be ({len(program)}, 6), got {np.shape(wrench)}")
    runs: list[DynamicRun] = []

    def arm(ctx: ExecutionContext) -> np.ndarray:
        W = part_wrench_to_tcp(cell, ctx.q, ctx.T_part_tool, ctx.wrench)
        run = simulate(robot, ctx.t, ctx.q, p, wrench=W, T_flange_tcp=T_ft)
        runs.append(run)
        return cell.tool_in_part(run.at(ctx.t).T_base_flange_arm)

    if part is not None:
        extra = [] if wrench is None else [_GivenWrench(np.asarray(wrench, float))]
        ex = execute(program, part, [*effects, *extra], iterations=iterations, tol=tol, arm=arm)
        return DynamicExecution(
            ex.T_part_tool, ex.radius, ex.wrench, ex.context, ex.iterations, ex.converged, runs[-1]
        )
    if effects:
        raise ValueError("effects need the part (engagement, cutter): pass part=")
    W = np.zeros((len(program), 6)) if wrench is None else np.asarray(wrench, float)
    T_nom = program.tcp_path()
    ctx = ExecutionContext(program.t, program.q, T_nom, np.zeros(len(program)), cell, None, W, None)
    T = arm(ctx)
    return DynamicExecution(T, np.full(len(program), np.nan), W, ctx, 1, True, runs[-1])
