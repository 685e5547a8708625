"""The tool frame's calibration error (TCP length, lateral offset and tool-axis direction).

The user's tool frame, as measured on the flange with a setting fixture (or on the fixed
spindle), is off from the real one by a constant rigid motion D = T_tool_nominal_tool_actual
in the tool frame. In both cell set-ups this is a right-multiplication of the nominal tool
pose: with the robot holding the spindle, T_flange_tool is off, and T_part_tool =
T_part_world T_world_flange T_flange_tool D; with the robot holding the part past a fixed
spindle, T_world_tool is off, and T_part_tool = T_part_world T_world_tool D. Either way
T_part_tool_actual = T_part_tool_nominal D = exp(Ad(T_part_tool_nominal) log D)
T_part_tool_nominal, so the left twist in the part frame is Ad(T_part_tool_nominal) log D,
exactly. Frames: tool (origin at the tip, z out of the tool towards the tip), part (twists).
Units: mm, rad.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from cam import se3
from compensation.effects.base import Effect, ExecutionContext, Param

__all__ = ["ToolFrameError", "tool_frame_offset"]


def tool_frame_offset(theta: np.ndarray, lever: float) -> np.ndarray:
    """D = T_tool_nominal_tool_actual (4, 4), mm, of theta = (dl, ax, ay, dx, dy).

    The real tool is a rigid body pivoting at c = (0, 0, -lever) of the nominal tool frame
    (the flange-side end): it is turned about c by the rotation vector (ax, ay, 0) rad, and
    its tip lies at (dx, dy, lever + dl) from c in the real tool's own frame (so dl is along
    the real axis, dx and dy across it): D = Trans(c) Rot(ax, ay) Trans(d - c), d = (dx, dy,
    dl). Exact (rotation matrices), not first order.
    """
    dl, ax, ay, dx, dy = np.asarray(theta, float)
    R = Rotation.from_rotvec([ax, ay, 0.0]).as_matrix()
    c = np.array([0.0, 0.0, -float(lever)])
    return se3.from_rotation_translation(R, c + R @ (np.array([dx, dy, dl]) - c))


def _hat_many(w: np.ndarray) -> np.ndarray:
    """Skew matrices (k, 3, 3) of the vectors w (k, 3)."""
    W = np.zeros((len(w), 3, 3))
    W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    return W - np.transpose(W, (0, 2, 1))


def _log_offset_jacobian(theta: np.ndarray, lever: float) -> np.ndarray:
    """d log(D) / d theta (6, 5), exact, for D of :func:`tool_frame_offset`.

    With phi = (ax, ay, 0), R = exp(phi^) and J_l, J_r the left and right Jacobians of
    SO(3): the rotation about c alone has the zero-pitch screw (c x phi, phi), and
    J_l(phi)^-1 R = J_r(phi)^-1, so log D = (c x phi + J_r(phi)^-1 d, phi) with
    J_r^-1 = I + phi^/2 + b(th) phi^2, b = 1/th^2 - (1 + cos th) / (2 th sin th).
    """
    dl, ax, ay, dx, dy = np.asarray(theta, float)
    phi = np.array([ax, ay, 0.0])
    d = np.array([dx, dy, dl])
    c = np.array([0.0, 0.0, -float(lever)])
    th = float(np.linalg.norm(phi))
    P = se3.hat(phi)
    if th < 0.1:  # the series: the closed forms cancel badly at small angles
        t2 = th * th
        b = 1 / 12 + t2 / 720 + t2**2 / 30240 + t2**3 / 1209600
        db_over_th = 1 / 360 + t2 / 7560 + t2**2 / 201600
    else:
        s, co = np.sin(th), np.cos(th)
        b = 1 / th**2 - (1 + co) / (2 * th * s)
        # b'(th) = -2/th^3 + (1 + co) / (2 th^2 s) + 1 / (2 th (1 - co))  (d/dth of the
        # second term, using (1 + co)/s = s/(1 - co)).
        db_over_th = (-2 / th**3 + (1 + co) / (2 * th**2 * s) + 1 / (2 * th * (1 - co))) / th
    Jr_inv = np.eye(3) + 0.5 * P + b * (P @ P)
    E = _hat_many(np.eye(3)[:2])  # hat(e_x), hat(e_y): the directions of ax and ay
    J = np.zeros((6, 5))
    # Columns of (dl, dx, dy): log D is affine in d.
    J[:3, 0], J[:3, 3], J[:3, 4] = Jr_inv[:, 2], Jr_inv[:, 0], Jr_inv[:, 1]
    for k in range(2):  # ax, ay
        dJ = 0.5 * E[k] + db_over_th * phi[k] * (P @ P) + b * (E[k] @ P + P @ E[k])
        J[:3, 1 + k] = np.cross(c, np.eye(3)[k]) + dJ @ d
        J[3 + k, 1 + k] = 1.0
    return J


def _adjoint_many(T: np.ndarray, zeta: np.ndarray) -> np.ndarray:
    """Ad(T_n) zeta for poses T (N, 4, 4) and twists zeta (6,) or (6, m): (N, 6) or
    (N, 6, m), a twist given in the tool frame expressed in the part frame."""
    Z = zeta.reshape(6, -1)
    R, p = T[:, :3, :3], T[:, :3, 3]
    w = np.einsum("nij,jm->nim", R, Z[3:])
    v = np.einsum("nij,jm->nim", R, Z[:3]) + np.cross(p[:, :, None], w, axis=1)
    out = np.concatenate([v, w], axis=1)
    return out[..., 0] if zeta.ndim == 1 else out


class ToolFrameError(Effect):
    """The tool frame's calibration error: the real tool is longer by ``dl`` (mm, the tip
    further out along tool +z), offset across its axis by ``dx``, ``dy`` (mm, tool frame),
    and its axis turned by ``ax``, ``ay`` (rad, about the tool frame's x and y axes) about a
    pivot ``lever`` mm behind the tip on the axis (the flange-side end of the tool frame);
    see :func:`tool_frame_offset` for the exact composition. Constant in the tool frame;
    T_part_tool_actual = T_part_tool_nominal D in both cell set-ups (the module docstring).
    A rotation about the tool axis itself is invisible to a spinning cutter and is not a
    parameter.

    Settings: ``lever`` mm (>= 0) or None. None: with the robot holding the spindle, the
    length of the cell's tool offset T_flange_tool's translation (the flange to the tip: the
    setting fixture sets the tool frame on the flange; it is the distance along the axis for
    a spindle in line with the flange, as in the sample cell; give ``lever`` for a spindle
    mounted off the flange's axis); with the robot holding the part, the tool's stick-out
    plus ``holder`` (mm, default 80, a free choice of the order of a short holder's gauge
    length: the fixed spindle's nose is where its tool frame is set). The lever only changes
    which combination of tilt and lateral offset is called a tilt: a tilt about one pivot is
    a tilt about another plus a lateral offset, so every lever spans the same deviations.

    Confusable by construction with :class:`~compensation.effects.library.SpindleTilt`
    (a tilt about the holder, ``pivot`` mm behind the tip): SpindleTilt(ax, ay) is
    ToolFrameError(ax, ay, dx = -(lever - pivot) ay, dy = (lever - pivot) ax) to first order
    (exactly with d = (R^T - I) (0, 0, lever - pivot), which adds a second-order dl). Its
    (dx, dy, dl) is also the steady offset (dx, dy, dz) of
    :class:`~compensation.effects.library.ThermalDrift`, told apart only by the drift's
    time constant.

    The deviation is exact (rotation matrices); not linear in the angles, so ``linear`` is
    False; the design matrix is exact (closed-form derivative of log D).
    """

    stage = "tool_pose"
    params = (
        Param("dl", "mm", 0.0, (-2.0, 2.0)),
        Param("ax", "rad", 0.0, (-0.01, 0.01)),
        Param("ay", "rad", 0.0, (-0.01, 0.01)),
        Param("dx", "mm", 0.0, (-2.0, 2.0)),
        Param("dy", "mm", 0.0, (-2.0, 2.0)),
    )

    def __init__(self, lever: float | None = None, holder: float = 80.0, **values: float) -> None:
        super().__init__(**values)
        self.lever, self.holder = lever, holder

    def lever_for(self, ctx: ExecutionContext) -> float:
        """The pivot's distance behind the tip (mm) in this context's cell (see the class
        docstring); ValueError for a negative or non-finite one."""
        if self.lever is not None:
            ell = float(self.lever)
        elif ctx.cell.setup == "robot_holds_spindle":
            ell = float(np.linalg.norm(ctx.cell.T_tool[:3, 3]))
        else:
            ell = float(ctx.tool.stick_out) + float(self.holder)
        if not (np.isfinite(ell) and ell >= 0):
            raise ValueError(
                f"ToolFrameError: the lever must be a finite length >= 0 mm, got {ell}"
            )
        return ell

    def deviation(self, ctx: ExecutionContext, theta: np.ndarray) -> np.ndarray:
        """Left twists (N, 6), part frame (v mm, w rad): log of T_nominal D(theta) T_nominal^-1."""
        zeta = se3.log_se3(tool_frame_offset(theta, self.lever_for(ctx)))
        return _adjoint_many(ctx.T_part_tool, zeta)

    def design_matrix(self, ctx, theta=None):
        theta = self.theta if theta is None else np.asarray(theta, float)
        J = _log_offset_jacobian(theta, self.lever_for(ctx))
        return _adjoint_many(ctx.T_part_tool, J).reshape(ctx.n * 6, len(self.params))
