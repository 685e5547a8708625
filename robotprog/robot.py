"""Robot models on Pinocchio: from a modified-DH table in TOML, or from a URDF file.

Pinocchio models are kept in SI units (m, kg, rad), as its dynamics algorithms expect; the
functions here take and return mm at the robotprog boundary. Pinocchio's camelCase stays
inside this module.

Modified DH (Khalil-Kleinfinger, the convention of the path-accuracy paper): joint i's frame
follows from joint i-1's by T = RotX(alpha_i) TransX(a_i) RotZ(theta_i) TransZ(d_i), with
theta_i = sign_i q_i + offset_i. Each joint becomes a placement RotX(alpha) TransX(a)
RotZ(offset) TransZ(d) (RotZ and TransZ commute) followed by a revolute joint about +z
(sign +1) or -z (sign -1); the flange frame sits on the last joint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np
import pinocchio as pin

from cam.errors import InputFileError, line_of_key, read_toml
from cam.paths import resolve_file_path

__all__ = [
    "MDHJoint",
    "Robot",
    "build_mdh_model",
    "load_robot",
    "mdh_to_urdf",
    "mdh_transform",
]

ROBOT_SCHEMA = "robomill-robot"


@dataclass(frozen=True)
class MDHJoint:
    """One row of a modified-DH table: lengths in m, angles in rad."""

    name: str
    sign: int
    offset: float
    d: float
    a: float
    alpha: float


def mdh_transform(alpha: float, a: float, theta: float, d: float) -> np.ndarray:
    """4x4 RotX(alpha) TransX(a) RotZ(theta) TransZ(d)."""
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array(
        [
            [ct, -st, 0.0, a],
            [ca * st, ca * ct, -sa, -sa * d],
            [sa * st, sa * ct, ca, ca * d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def build_mdh_model(
    joints: list[MDHJoint], name: str = "robot", masses: list[float] | None = None
) -> pin.Model:
    """A pin.Model of a serial chain from MDH rows, with an OP_FRAME "flange" on the last
    joint. ``masses`` (kg per link) give each link a point mass at its joint origin (rough
    inertias for the quasi-static and dynamic models; 0 when unknown)."""
    model = pin.Model()
    model.name = name
    parent = 0
    for i, j in enumerate(joints):
        T = mdh_transform(j.alpha, j.a, j.offset, j.d)
        placement = pin.SE3(T[:3, :3], T[:3, 3])
        axis = np.array([0.0, 0.0, 1.0 if j.sign > 0 else -1.0])
        jmodel = pin.JointModelRevoluteUnaligned(axis)
        parent = model.addJoint(parent, jmodel, placement, j.name)
        m = 0.0 if masses is None else float(masses[i])
        inertia = pin.Inertia(m, np.zeros(3), np.eye(3) * max(m, 1e-6) * 1e-3)
        model.appendBodyToJoint(parent, inertia, pin.SE3.Identity())
    model.addFrame(pin.Frame("flange", parent, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    return model


def mdh_to_urdf(
    joints: list[MDHJoint],
    name: str = "robot",
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
    velocity: np.ndarray | None = None,
) -> str:
    """URDF text of the same chain (massless links; revolute joints with the given limits in
    rad and rad/s, continuous joints without), so that other tools, and Pinocchio's own URDF
    parser, can read an MDH robot."""
    from scipy.spatial.transform import Rotation

    links = ['  <link name="link0"/>']
    body = []
    for i, j in enumerate(joints, start=1):
        T = mdh_transform(j.alpha, j.a, j.offset, j.d)
        rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz")
        xyz = " ".join(f"{x:.12g}" for x in T[:3, 3])
        links.append(f'  <link name="link{i}"/>')
        limit, kind = "", "continuous"
        if lower is not None and upper is not None and velocity is not None:
            kind = "revolute"
            limit = (
                f'    <limit lower="{lower[i - 1]:.15g}" upper="{upper[i - 1]:.15g}" '
                f'effort="0" velocity="{velocity[i - 1]:.15g}"/>\n'
            )
        body.append(
            f'  <joint name="{j.name}" type="{kind}">\n'
            f'    <parent link="link{i - 1}"/><child link="link{i}"/>\n'
            f'    <origin xyz="{xyz}" rpy="{" ".join(f"{x:.15g}" for x in rpy)}"/>\n'
            f'    <axis xyz="0 0 {1 if j.sign > 0 else -1}"/>\n{limit}  </joint>'
        )
    return (
        f'<?xml version="1.0"?>\n<robot name="{name}">\n'
        + "\n".join(links)
        + "\n"
        + "\n".join(body)
        + "\n</robot>\n"
    )


@dataclass(frozen=True, eq=False)
class Robot:
    """A robot: its Pinocchio model (SI) and the limits robomill checks against.

    lower, upper : (n,) joint position limits, rad; velocity : (n,) rad/s; stiffness : (n,)
    Nm/rad (NaN where unknown); flange_frame : Pinocchio frame id of the flange.
    """

    name: str
    model: pin.Model
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    stiffness: np.ndarray
    flange_frame: int
    source: Path | None = None
    mdh: tuple[MDHJoint, ...] = field(default=(), repr=False)

    @property
    def nq(self) -> int:
        return self.model.nq

    @cached_property
    def data(self) -> pin.Data:
        """Pinocchio work buffer of this robot (the model stays constant)."""
        return self.model.createData()

    def fk(self, q: np.ndarray) -> np.ndarray:
        """T_base_flange (4, 4) in mm for joint angles q : (n,) rad."""
        data = self.data
        pin.framesForwardKinematics(self.model, data, np.asarray(q, float))
        T = data.oMf[self.flange_frame].homogeneous.copy()
        T[:3, 3] *= 1000.0
        return T

    def fk_many(self, Q: np.ndarray) -> np.ndarray:
        """T_base_flange (k, 4, 4) in mm for Q : (k, n) rad."""
        return self._memo("fk", Q, self._fk_many)

    def _fk_many(self, Q: np.ndarray) -> np.ndarray:
        data = self.data
        out = np.empty((len(Q), 4, 4))
        for i, q in enumerate(Q):
            pin.framesForwardKinematics(self.model, data, q)
            out[i] = data.oMf[self.flange_frame].homogeneous
        out[:, :3, 3] *= 1000.0
        return out

    @cached_property
    def _recent(self) -> dict:
        return {}

    def _memo(self, kind: str, Q: np.ndarray, compute) -> np.ndarray:
        """compute(Q) for a (k, n) joint path, remembered for the last few paths: the
        execution and the effects ask for the same path's kinematics many times."""
        Q = np.ascontiguousarray(Q, float)
        key = (kind, Q.shape, Q.tobytes())
        recent = self._recent
        if key not in recent:
            if len(recent) >= _MEMO_PATHS:
                del recent[next(iter(recent))]
            recent[key] = compute(Q)
            recent[key].flags.writeable = False
        return recent[key].copy()

    def with_link_errors(self, dl: np.ndarray) -> Robot:
        """The same robot with every joint placement lengthened by dl : (n,) mm along its
        own translation (a link-length calibration error; zero-length placements stay)."""
        model = pin.Model(self.model)  # a copy: this robot's model stays as it is
        for i, d in enumerate(np.asarray(dl, float), start=1):
            M = model.jointPlacements[i]
            t = np.array(M.translation)
            length = np.linalg.norm(t)
            if length > 0 and d != 0:
                M.translation = t * (1.0 + d / 1000.0 / length)
                model.jointPlacements[i] = M
        return replace(self, model=model)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, n) flange Jacobian in the base frame (LOCAL_WORLD_ALIGNED): rows v (mm/rad)
        then w (rad/rad)."""
        data = self.data
        q = np.asarray(q, float)
        pin.computeJointJacobians(self.model, data, q)
        pin.updateFramePlacements(self.model, data)
        J = pin.getFrameJacobian(
            self.model, data, self.flange_frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        ).copy()
        J[:3] *= 1000.0
        return J

    def jacobians(self, Q: np.ndarray) -> np.ndarray:
        """(k, 6, n) flange Jacobians of :meth:`jacobian` along a path Q : (k, n) rad."""
        return self._memo("jacobian", Q, lambda Q: np.array([self.jacobian(q) for q in Q]))


_MEMO_PATHS = 8  # joint paths whose kinematics a Robot remembers


def _fail(path: Path, text: str, table: str, key: str | None, problem: str, index: int = 0):
    field_name = (
        f"{table}[{index}].{key}" if table == "joint" else ".".join(x for x in (table, key) if x)
    )
    raise InputFileError(path, field_name, problem, line_of_key(text, table, key, index))


def _build_urdf(path: Path, text: str, urdf_path: Path) -> pin.Model:
    """Pinocchio's model of the URDF file named by the robot file ``path`` (field ``urdf``);
    a missing, unreadable or broken URDF is an InputFileError naming both files. urdfdom
    writes its own complaint to the process's stderr: it is caught and put in the message."""
    import os
    import tempfile
    import xml.etree.ElementTree as ET

    if not urdf_path.is_file():
        _fail(path, text, "", "urdf", f"URDF file {urdf_path} not found")
    try:
        ET.parse(urdf_path)
    except (ET.ParseError, OSError, UnicodeDecodeError) as exc:
        _fail(path, text, "", "urdf", f"URDF file {urdf_path} is not valid XML ({exc})")
    with tempfile.TemporaryFile() as err:
        saved = os.dup(2)
        os.dup2(err.fileno(), 2)
        try:
            return pin.buildModelFromUrdf(str(urdf_path))
        except (ValueError, RuntimeError) as exc:
            os.dup2(saved, 2)
            err.seek(0)
            said = [x.strip() for x in err.read().decode("utf-8", "replace").splitlines()]
            why = next((x.removeprefix("Error:").strip() for x in said if x), str(exc))
            _fail(path, text, "", "urdf", f"URDF file {urdf_path} is not a valid URDF ({why})")
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def _number(
    path, text, t, table, key, index=0, default=None, positive=False, nonneg=False
) -> float:
    if key not in t:
        if default is not None:
            return default
        _fail(path, text, table, None, f"missing required key '{key}'", index)
    x = t[key]
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        _fail(path, text, table, key, f"must be a finite number, got {x!r}", index)
    if positive and x <= 0:
        _fail(path, text, table, key, f"must be positive, got {x!r}", index)
    if nonneg and x < 0:
        _fail(path, text, table, key, f"must not be negative, got {x!r}", index)
    return float(x)


_JOINT_KEYS = {
    "name",
    "sign",
    "offset_deg",
    "d",
    "a",
    "alpha_deg",
    "lower_deg",
    "upper_deg",
    "velocity_deg_s",
    "stiffness_nm_per_rad",
    "mass_kg",
}
_TOP_KEYS = {
    "format",
    "version",
    "name",
    "description",
    "length_unit",
    "kinematics",
    "urdf",
    "flange_frame",
    "joint",
}


def load_robot(path: str | Path) -> Robot:
    """Read a robot file (schema ``robomill-robot`` v1): an MDH table, or a URDF reference
    with robomill's limits and stiffness per joint. Raises InputFileError on problems."""
    path = Path(path)
    text, data = read_toml(path)
    for key in data:
        if key not in _TOP_KEYS:
            _fail(path, text, "", key, f"unknown key (allowed: {', '.join(sorted(_TOP_KEYS))})")
    if data.get("format") != ROBOT_SCHEMA:
        _fail(path, text, "", "format", f"must be {ROBOT_SCHEMA!r}")
    if data.get("version") != 1:
        _fail(path, text, "", "version", "this robomill reads version 1")
    unit = data.get("length_unit")
    scale = {"m": 1.0, "mm": 1e-3}.get(unit)
    if scale is None:
        _fail(path, text, "", "length_unit", f'must be "m" or "mm", got {unit!r}')
    kind = data.get("kinematics")
    rows = data.get("joint")
    if not isinstance(rows, list) or not rows:
        _fail(path, text, "", None, "needs [[joint]] entries (one per axis)")
    joints, lower, upper, vel, stiff, masses = [], [], [], [], [], []
    for i, t in enumerate(rows):
        for key in t:
            if key not in _JOINT_KEYS:
                _fail(path, text, "joint", key, "unknown key", i)
        name = t.get("name", f"joint{i + 1}")
        if kind == "mdh":
            sign = t.get("sign", 1)
            if sign not in (1, -1):
                _fail(path, text, "joint", "sign", "must be 1 or -1", i)
            joints.append(
                MDHJoint(
                    name,
                    sign,
                    math.radians(_number(path, text, t, "joint", "offset_deg", i, 0.0)),
                    _number(path, text, t, "joint", "d", i, 0.0) * scale,
                    _number(path, text, t, "joint", "a", i, 0.0) * scale,
                    math.radians(_number(path, text, t, "joint", "alpha_deg", i, 0.0)),
                )
            )
        # A URDF carries its own limits; the file may leave them out (NaN: the URDF's).
        nan = float("nan") if kind == "urdf" else None
        lo = _number(path, text, t, "joint", "lower_deg", i, nan)
        hi = _number(path, text, t, "joint", "upper_deg", i, nan)
        if hi <= lo:
            _fail(path, text, "joint", "upper_deg", f"must exceed lower_deg ({lo})", i)
        lower.append(math.radians(lo))
        upper.append(math.radians(hi))
        v = _number(path, text, t, "joint", "velocity_deg_s", i, nan, positive=True)
        vel.append(math.radians(v))
        absent = float("nan")  # no stiffness: a model that needs it says so
        stiff.append(_number(path, text, t, "joint", "stiffness_nm_per_rad", i, absent, True))
        masses.append(_number(path, text, t, "joint", "mass_kg", i, 0.0, nonneg=True))
    if kind == "mdh":
        model = build_mdh_model(joints, str(data.get("name", path.stem)), masses)
        frame = model.getFrameId("flange")
    elif kind == "urdf":
        urdf = data.get("urdf")
        if not isinstance(urdf, str):
            _fail(path, text, "", "urdf", "needs the URDF file name (relative to this file)")
        urdf_path = resolve_file_path(path, urdf, "urdf", line_of_key(text, "", "urdf"))
        model = _build_urdf(path, text, urdf_path)
        if model.nq != len(rows):
            _fail(
                path,
                text,
                "",
                "joint",
                f"the URDF has {model.nq} joints, the file lists {len(rows)}",
            )
        name = data.get("flange_frame")
        if not isinstance(name, str) or not model.existFrame(name):
            _fail(path, text, "", "flange_frame", "must name a frame of the URDF")
        frame = model.getFrameId(name)
        lower = np.where(np.isnan(lower), model.lowerPositionLimit, lower)
        upper = np.where(np.isnan(upper), model.upperPositionLimit, upper)
        vel = np.where(np.isnan(vel), model.velocityLimit, vel)
        if np.any(~np.isfinite(lower) | ~np.isfinite(upper)) or np.any(vel <= 0):
            _fail(
                path,
                text,
                "joint",
                None,
                "every joint needs position and velocity limits (in the URDF or in this file)",
            )
        for i, m in enumerate(masses):
            if m > 0:  # approximate: a point mass at the link's joint origin
                model.inertias[i + 1] = pin.Inertia(m, np.zeros(3), np.eye(3) * m * 1e-3)
    else:
        _fail(path, text, "", "kinematics", f'must be "mdh" or "urdf", got {kind!r}')
    return Robot(
        str(data.get("name", path.stem)),
        model,
        np.asarray(lower, float),
        np.asarray(upper, float),
        np.asarray(vel, float),
        np.array(stiff),
        frame,
        path,
        tuple(joints),
    )
