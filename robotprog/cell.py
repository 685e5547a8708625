"""Robot cells (``cell.toml``, schema ``robomill-cell`` v1): robot, placements, tool.

Frames (``T_a_b`` = pose of b in a, mm): world, base (robot), flange, tool, part. The tool
frame has its origin at the cutter tip (centre of the end face) and z pointing out of the
tool, from the spindle towards the tip; a CL axis (tip towards spindle) is therefore -z.

Two set-ups share one description:
- ``robot_holds_spindle`` (the flank-milling paper): ``T_flange_tool`` is the spindle and
  cutter on the flange, ``T_world_part`` places the part;
- ``robot_holds_part`` (the milling-ILC paper): ``T_flange_part`` is the part in the
  gripper, ``T_world_tool`` the fixed spindle.
Either way a CL pose given in the part frame becomes a flange target in the base frame
through :meth:`Cell.flange_targets`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from cam import se3
from cam.errors import InputFileError, check_header, line_of_key, read_toml
from cam.paths import resolve_file_path
from robotprog.robot import Robot, load_robot

__all__ = ["CELL_SCHEMA", "Cell", "load_cell", "read_pose", "tool_poses"]

CELL_SCHEMA = "robomill-cell"
_TOP = {
    "format",
    "version",
    "name",
    "description",
    "units",
    "robot",
    "setup",
    "controller_cycle_s",
    "base",
    "part",
    "tool",
}
_SETUPS = ("robot_holds_spindle", "robot_holds_part")


@dataclass(frozen=True, eq=False)
class Cell:
    """A robot cell; transforms are 4x4 in mm (see the module docstring)."""

    name: str
    robot: Robot
    setup: str
    T_world_base: np.ndarray
    T_part: np.ndarray  # T_world_part or T_flange_part, by setup
    T_tool: np.ndarray  # T_flange_tool or T_world_tool, by setup
    cycle: float  # controller interpolation cycle, s
    path: Path | None = None

    def flange_targets(self, T_part_tool: np.ndarray) -> np.ndarray:
        """T_base_flange (k, 4, 4) that put the tool at T_part_tool (k, 4, 4)."""
        T_base_world = se3.invert(self.T_world_base)
        if self.setup == "robot_holds_spindle":
            T_tool_flange = se3.invert(self.T_tool)
            return T_base_world @ self.T_part @ T_part_tool @ T_tool_flange
        # The part moves with the flange: T_world_tool = T_world_flange T_flange_part T_part_tool.
        T_part_flange = se3.invert(self.T_part)
        return T_base_world @ self.T_tool @ np.linalg.inv(T_part_tool) @ T_part_flange

    def tool_in_part(self, T_base_flange: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`flange_targets`: T_part_tool (k, 4, 4) of flange poses."""
        T_world_flange = self.T_world_base @ T_base_flange
        if self.setup == "robot_holds_spindle":
            return se3.invert(self.T_part) @ T_world_flange @ self.T_tool
        T_world_part = T_world_flange @ self.T_part
        return np.linalg.inv(T_world_part) @ self.T_tool

    def reflector_in_world(self, T_part_tool: np.ndarray, r: np.ndarray) -> np.ndarray:
        """(k, 3) mm, world frame: where a reflector at r (3,) mm on the moving body sits
        when the tool is at T_part_tool (k, 4, 4): r in the tool frame when the robot holds
        the spindle, in the part frame when it holds the part."""
        r1 = np.append(np.asarray(r, float), 1.0)
        if self.setup == "robot_holds_spindle":  # the reflector rides on the spindle
            return np.einsum("ij,njk,k->ni", self.T_part, T_part_tool, r1)[:, :3]
        # On the part, which the arm carries past the fixed spindle.
        return np.einsum("ij,njk,k->ni", self.T_tool, np.linalg.inv(T_part_tool), r1)[:, :3]


def tool_poses(tips: np.ndarray, axes: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """T_part_tool (k, 4, 4) of CL poses: origin at the tip, z = -axis (out of the tool),
    x turned by phi (rad) about z from a reference direction fixed along the path.

    tips, axes : (k, 3) part frame (axes from tip towards spindle); phi : (k,) rad.
    The reference x is the part's x axis projected onto the plane normal to z (its y axis
    where the tool is parallel to x), so phi means the same thing along a path.
    """
    z = -np.asarray(axes, float)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    ref = np.tile([1.0, 0.0, 0.0], (len(z), 1))
    near = np.abs(z[:, 0]) > 0.9
    ref[near] = [0.0, 1.0, 0.0]
    x0 = ref - np.einsum("ij,ij->i", ref, z)[:, None] * z
    x0 /= np.linalg.norm(x0, axis=1, keepdims=True)
    y0 = np.cross(z, x0)
    c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
    x = c * x0 + s * y0
    y = np.cross(z, x)
    T = np.tile(np.eye(4), (len(z), 1, 1))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2], T[:, :3, 3] = x, y, z, tips
    return T


def read_pose(
    path: Path, text: str, data: dict, table: str, extra: tuple[str, ...] = ()
) -> np.ndarray:
    """4x4 transform (mm) from a TOML table with ``xyz`` (mm) and ``rpy_deg`` (x-y-z Euler
    angles, degrees); ``extra`` keys may stand beside them. InputFileError otherwise."""
    t = data.get(table)
    if not isinstance(t, dict):
        raise InputFileError(path, table, f"missing section [{table}] (xyz in mm, rpy_deg)")
    for key in t:
        if key not in ("xyz", "rpy_deg", *extra):
            raise InputFileError(
                path,
                f"{table}.{key}",
                f"unknown key (allowed: {', '.join(('xyz', 'rpy_deg', *extra))})",
                line_of_key(text, table, key),
            )
    vals = []
    for key in ("xyz", "rpy_deg"):
        v = t.get(key)
        try:
            a = np.array(v, dtype=float)
        except (TypeError, ValueError):
            a = np.array([])
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise InputFileError(
                path,
                f"{table}.{key}",
                "must be three finite numbers",
                line_of_key(text, table, key if key in t else None),
            )
        vals.append(a)
    R = Rotation.from_euler("xyz", np.radians(vals[1])).as_matrix()
    return se3.from_rotation_translation(R, vals[0])


def load_cell(path: str | Path) -> Cell:
    """Read a cell file; the robot file is found relative to it. InputFileError on problems."""
    path = Path(path)
    text, data = read_toml(path)
    check_header(path, text, data, CELL_SCHEMA, _TOP)
    if data.get("units") != "mm":
        raise InputFileError(
            path, "units", 'lengths must be in mm (units = "mm")', line_of_key(text, "", "units")
        )
    setup = data.get("setup")
    if setup not in _SETUPS:
        raise InputFileError(
            path, "setup", f"must be one of {', '.join(_SETUPS)}", line_of_key(text, "", "setup")
        )
    robot_file = data.get("robot")
    if not isinstance(robot_file, str):
        raise InputFileError(path, "robot", "needs the robot file (relative to this file)")
    robot = load_robot(resolve_file_path(path, robot_file, "robot", line_of_key(text, "", "robot")))
    cycle = data.get("controller_cycle_s", 0.004)
    # Controllers interpolate at 0.4 to 12 ms; a cycle below 0.1 ms asks for millions of
    # samples a second (the program's size is checked again against the memory limit).
    if isinstance(cycle, bool) or not isinstance(cycle, (int, float)) or not 1e-4 <= cycle < 1:
        raise InputFileError(
            path,
            "controller_cycle_s",
            f"needs a finite number in [0.0001, 1) s, got {cycle!r}",
            line_of_key(text, "", "controller_cycle_s"),
        )
    return Cell(
        name=str(data.get("name", path.stem)),
        robot=robot,
        setup=setup,
        T_world_base=read_pose(path, text, data, "base"),
        T_part=read_pose(path, text, data, "part"),
        T_tool=read_pose(path, text, data, "tool"),
        cycle=float(cycle),
        path=path,
    )
