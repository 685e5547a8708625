"""The rigid-body side of the dynamic model: the robot's Pinocchio model with a TCP frame,
the joint torques of a TCP wrench and the joint-space mass matrix.

Units: rad, kg m^2, N m on the joints; poses in mm (Pinocchio's metres inside); wrenches as
force (N) and moment (N mm), base-frame components.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

__all__ = ["external_torque", "mass_matrix", "tcp_model"]


def mass_matrix(model: pin.Model, q: np.ndarray) -> np.ndarray:
    """M(q) (n, n) kg m^2 of ``model`` at joint angles q (n,) rad (symmetric)."""
    M = pin.crba(model, model.createData(), np.asarray(q, float))
    return np.triu(M) + np.triu(M, 1).T


def tcp_model(robot, T_flange_tcp: np.ndarray | None) -> tuple[pin.Model, int]:
    """A copy of the robot's model with a "tcp" frame at T_flange_tcp (mm) on the flange."""
    model = pin.Model(robot.model)
    fl = robot.model.frames[robot.flange_frame]
    T = np.eye(4) if T_flange_tcp is None else np.asarray(T_flange_tcp, float)
    placement = fl.placement * pin.SE3(T[:3, :3], T[:3, 3] / 1000.0)
    fid = model.addFrame(pin.Frame("tcp", fl.parentJoint, placement, pin.FrameType.OP_FRAME))
    return model, fid


def external_torque(model, data, fid, q, W) -> np.ndarray:
    """Joint torques J^T W (n,), N m, of the wrench W (6,) (N, N mm) at the TCP frame,
    base-frame components."""
    J = pin.computeFrameJacobian(model, data, q, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    return J[:3].T @ W[:3] + J[3:].T @ (W[3:] / 1000.0)
