"""The 3-D scene of the UI: geometry built from the workspace (pure numpy functions) and
its rendering into a viser scene (:class:`SceneView`).

The scene is in metres, the cell's world frame (robot base, tracker); the part's content
hangs under a node at T_world_part, in part-frame coordinates (mm / 1000), so it moves
with the flange when the robot holds the part. Signed errors are drawn along the design
surface's outward normal, exaggerated by a factor: p = S(u, v) + k e(u, v) n(u, v).
The robot's sample URDFs carry no visual meshes, so links are drawn as cylinders between
the joint origins Pinocchio computes from the URDF.
"""

from __future__ import annotations

import threading

import numpy as np
from scipy.spatial.transform import Rotation

from web.colors import colour_limit, diverging_rgb

__all__ = [
    "MAPS",
    "M_PER_MM",
    "SceneView",
    "cylinder_instances",
    "displaced",
    "grid_faces",
    "interpolate_on_grid",
    "joint_points",
    "region_outline",
    "surface_grid",
    "wxyz_of",
]

M_PER_MM = 1e-3
# The maps a user can colour the part by: key -> label on the page.
MAPS = {
    "measured": "measured error",
    "systematic": "systematic field",
    "predicted": "model prediction",
    "residual": "residual (measured - model)",
    "machined": "machined surface (simulation truth)",
}


def surface_grid(surface, n_u: int = 101, n_v: int = 21):
    """(U, V) (n,) u-major parameters of an n_u x n_v grid over the domain and the points
    P, outward unit normals N (n, 3), mm, part frame."""
    (u0, u1), (v0, v1) = surface.domain
    U, V = np.meshgrid(np.linspace(u0, u1, n_u), np.linspace(v0, v1, n_v), indexing="ij")
    U, V = U.ravel(), V.ravel()
    return U, V, surface.evaluate(U, V), surface.normals(U, V)


def grid_faces(n_u: int, n_v: int) -> np.ndarray:
    """(2 (n_u - 1)(n_v - 1), 3) triangles of a u-major n_u x n_v vertex grid."""
    i, j = np.meshgrid(np.arange(n_u - 1), np.arange(n_v - 1), indexing="ij")
    a = (i * n_v + j).ravel()
    return np.concatenate(
        [np.column_stack([a, a + n_v, a + n_v + 1]), np.column_stack([a, a + n_v + 1, a + 1])]
    )


def interpolate_on_grid(uv: np.ndarray, values: np.ndarray, U: np.ndarray, V: np.ndarray):
    """Values (n,) mm at the parameters U, V (n,), linear over a Delaunay triangulation of
    the measured parameters uv : (k, 2) with values : (k,); NaN outside their convex hull
    (nothing is extrapolated beyond the probed region)."""
    from scipy.interpolate import LinearNDInterpolator

    uv = np.asarray(uv, float)
    ok = np.isfinite(values) & np.all(np.isfinite(uv), axis=1)
    if ok.sum() < 3:
        return np.full(U.shape, np.nan)
    f = LinearNDInterpolator(uv[ok], np.asarray(values, float)[ok])
    return f(np.column_stack([U, V]))


def displaced(P: np.ndarray, N: np.ndarray, values: np.ndarray, factor: float) -> np.ndarray:
    """P + factor * values * N, (n, 3) mm; NaN values stay on the design surface."""
    return P + (factor * np.nan_to_num(np.asarray(values, float)))[:, None] * N


def wxyz_of(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) scalar first, of rotation matrices R : (..., 3, 3)."""
    q = Rotation.from_matrix(np.reshape(R, (-1, 3, 3))).as_quat()  # x, y, z, w
    return np.reshape(q[:, [3, 0, 1, 2]], (*np.shape(R)[:-2], 4))


def cylinder_instances(a: np.ndarray, b: np.ndarray):
    """Poses of unit cylinders (radius 1, z from 0 to 1) stretched from a to b : (k, 3):
    positions (k, 3) = a, quaternions wxyz (k, 4) turning z onto b - a, lengths (k,)."""
    d = np.asarray(b, float) - np.asarray(a, float)
    length = np.linalg.norm(d, axis=1)
    z = np.where(length[:, None] > 1e-12, d / np.maximum(length, 1e-12)[:, None], [0, 0, 1.0])
    # Shortest rotation from +z to z: axis e_z x z, angle acos(z_z); antiparallel: about x.
    axis = np.cross([0.0, 0.0, 1.0], z)
    s = np.linalg.norm(axis, axis=1)
    angle = np.arctan2(s, z[:, 2])
    axis = np.where(s[:, None] > 1e-12, axis / np.maximum(s, 1e-12)[:, None], [1.0, 0, 0])
    q = Rotation.from_rotvec(axis * angle[:, None]).as_quat()
    return np.asarray(a, float), q[:, [3, 0, 1, 2]], length


def joint_points(robot, T_world_base: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(n + 2, 3) mm, world frame: the base origin, every joint origin and the flange of
    ``robot`` at joints q : (n,) rad (Pinocchio forward kinematics of its URDF or MDH
    model)."""
    import pinocchio as pin

    data = robot.data
    pin.framesForwardKinematics(robot.model, data, np.asarray(q, float))
    pts = [np.zeros(3)]
    pts += [np.array(data.oMi[j].translation) * 1000.0 for j in range(1, robot.model.njoints)]
    pts.append(np.array(data.oMf[robot.flange_frame].translation) * 1000.0)
    P = np.array(pts)
    return P @ T_world_base[:3, :3].T + T_world_base[:3, 3]


def region_outline(surface, u_range, v_range, n: int = 24) -> np.ndarray:
    """(4 n, 2, 3) line segments, mm, part frame: the boundary of the parameter box
    u_range x v_range on ``surface``, lifted 0.05 mm along the normal so it is not hidden
    by the surface."""
    (ua, ub), (va, vb) = u_range, v_range
    t = np.linspace(0.0, 1.0, n, endpoint=False)
    du, dv = ub - ua, vb - va
    loop_u = np.concatenate([ua + du * t, np.full(n, ub), ub - du * t, np.full(n, ua), [ua]])
    loop_v = np.concatenate([np.full(n, va), va + dv * t, np.full(n, vb), vb - dv * t, [va]])
    P = surface.evaluate(loop_u, loop_v) + 0.05 * surface.normals(loop_u, loop_v)
    return np.stack([P[:-1], P[1:]], axis=1)


def _unit_cylinder(sections: int = 24) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    c = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=sections)
    v = np.array(c.vertices)
    v[:, 2] += 0.5  # z from 0 to 1
    return v, np.array(c.faces)


def _to_m(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, position in m) of a 4x4 transform in mm."""
    return wxyz_of(T[:3, :3]), T[:3, 3] * M_PER_MM


class SceneView:
    """Renders a :class:`web.state.Workspace` into ``scene`` (a viser SceneApi). The view
    settings (map, exaggeration, layers, time on the program) live here, server-side, so
    every browser tab sees the same picture."""

    def __init__(self, scene, workspace) -> None:
        self.scene = scene
        self.ws = workspace
        self.map = "measured"
        self.exaggeration = 20.0
        self.time = 0.0
        self.layers = {
            "design": True,
            "map": True,
            "points": True,
            "regions": True,
            "path": True,
            "robot": False,  # shown in the cell view; near the part the spindle hides it
            "frames": True,
            "floor": False,  # the cell view shows it; in the part view it is only clutter
        }
        self.limit = workspace.tolerance  # mm, the colour limit of the current map
        self._lock = threading.RLock()
        self._grid = None  # (U, V, P, N) of the part
        self._cyl = _unit_cylinder()
        self._h: dict[str, object] = {}
        self._tcp = None  # T_part_tool (N, 4, 4) of the program's samples
        self._area: float | None = None  # mm^2 of the design surface

    def add_floor(self) -> None:
        """A floor grid at z = 0 of the world (the cell's scale: 0.5 m cells)."""
        self._h["floor"] = self.scene.add_grid(
            "/cell/floor",
            width=8.0,
            height=8.0,
            cell_size=0.5,
            section_size=2.0,
            position=(1.0, 0.0, 0.0),
            visible=self.layers["floor"],
        )

    # --- the part and its maps -------------------------------------------------------

    def render(self, topics: frozenset[str]) -> None:
        """Redraw what the ``topics`` of a workspace change touch."""
        with self._lock:
            if self.ws.part is None and "part" in self._h:
                self._drop("/cell/part")
            if self.ws.program is None and "robot" in self._h:
                for node in ("/cell/robot", "/cell/part/path", "/cell/part/cutter"):
                    self._drop(node)
            if "part" in topics or "cell" in topics:
                self._part()
            if topics & {"part", "cell", "program"}:
                self._program()
            if topics & {"part", "cell", "world", "measurement"}:
                self._frames()
            if topics & {"part", "measurement", "diagnosis", "points", "tolerance"}:
                self.draw_maps()

    def _drop(self, prefix: str) -> None:
        """Remove the node ``prefix`` and every node under it (each once: removing a node
        takes its children along)."""
        inside = {
            k: h.name
            for k, h in self._h.items()
            if h.name == prefix or h.name.startswith(prefix + "/")
        }
        names = set(inside.values())
        for k, name in inside.items():
            parts = name.split("/")
            ancestors = {"/".join(parts[:i]) for i in range(2, len(parts))}
            if not ancestors & names:
                self._h[k].remove()
        for k in inside:
            self._h.pop(k)
        if prefix == "/cell/part":
            self._grid = None
        if prefix == "/cell/robot":
            self._tcp = None

    def _T_world_part(self) -> np.ndarray:
        cell = self.ws.cell
        if cell is None:
            return np.eye(4)
        if cell.setup == "robot_holds_spindle":
            return cell.T_part
        prog = self.ws.program
        if prog is None:
            return np.eye(4)
        i = self._sample()
        return cell.T_world_base @ cell.robot.fk(prog.q[i]) @ cell.T_part

    def _part(self) -> None:
        from cam.surface import tessellate

        part = self.ws.part
        if part is None:
            return
        wxyz, pos = _to_m(self._T_world_part())
        if "part" in self._h:  # re-adding the node would drop the nodes under it
            self._h["part"].wxyz, self._h["part"].position = wxyz, pos
        else:
            self._h["part"] = self.scene.add_frame(
                "/cell/part", show_axes=False, wxyz=wxyz, position=pos
            )
        mesh = tessellate(part.surface, 0.01).mesh
        self._h["design"] = self.scene.add_mesh_simple(
            "/cell/part/design",
            np.asarray(mesh.vertices) * M_PER_MM,
            np.asarray(mesh.faces),
            color=(175, 180, 190),
            opacity=0.3,
            side="double",
            visible=self.layers["design"],
        )
        self._grid = surface_grid(part.surface)
        self._area = None
        self._h["part_axes"] = self.scene.add_frame(
            "/cell/part/frame",
            axes_length=0.02,
            axes_radius=0.0008,
            visible=self.layers["frames"],
        )
        self._h["part_label"] = self.scene.add_label(
            "/cell/part/frame/label", "part frame", visible=self.layers["frames"]
        )

    def map_values(self) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """(uv (k, 2), values at the measured points (k,), values on the surface grid (n,))
        of the current map, mm; Nones where there is nothing to show."""
        maps = self.ws.maps()
        key = self.map
        if key == "machined":
            sim = self.ws.simulation
            pts = maps.get("measured")
            if sim is None or self._grid is None:
                return (pts[0], pts[1], None) if pts else (None, None, None)
            U, V = self._grid[0], self._grid[1]
            inside = (U >= sim.cut.u[0]) & (U <= sim.cut.u[-1])
            inside &= (V >= sim.cut.v[0]) & (V <= sim.cut.v[-1])
            grid = np.full(U.shape, np.nan)
            grid[inside] = sim.cut.error_at(np.column_stack([U[inside], V[inside]]))
            return (pts[0], pts[1], grid) if pts else (None, None, grid)
        if key not in maps:
            return None, None, None
        uv, vals = maps[key]
        if self._grid is None:
            return uv, vals, None
        U, V = self._grid[0], self._grid[1]
        m = self.ws.measurement
        if key == "systematic" and m is not None:
            grid = m.decomposition.field(U, V)
            ok = m.valid
            # The field is fitted over the probed region only: beyond it, show nothing.
            out = (U < m.u[ok].min()) | (U > m.u[ok].max())
            out |= (V < m.v[ok].min()) | (V > m.v[ok].max())
            grid = np.where(out, np.nan, grid)
        else:
            grid = interpolate_on_grid(uv, vals, U, V)
        return uv, vals, grid

    def draw_maps(self) -> None:
        """The map surface, the measured points and the failing regions in the current map
        colours; sets :attr:`limit` (mm) for the colour bar."""
        with self._lock:
            part = self.ws.part
            if part is None or self._grid is None:
                return
            uv, vals, grid = self.map_values()
            both = [x for x in (vals, grid) if x is not None]
            tol = self.ws.tolerance
            self.limit = colour_limit(np.concatenate(both), tol) if both else tol
            P, N = self._grid[2], self._grid[3]
            nu, nv = 101, 21
            if grid is not None:
                import trimesh

                X = displaced(P, N, grid, self.exaggeration) * M_PER_MM
                rgb = diverging_rgb(grid, self.limit)
                mesh = trimesh.Trimesh(
                    X,
                    grid_faces(nu, nv),
                    vertex_colors=np.column_stack([rgb, np.full(len(rgb), 255)]),
                    process=False,
                )
                self._h["map"] = self.scene.add_mesh_trimesh(
                    "/cell/part/map", mesh, visible=self.layers["map"]
                )
            elif "map" in self._h:
                self._h.pop("map").remove()
            if vals is not None:
                self.show_points(uv, vals)
            elif "points" in self._h:
                self._h.pop("points").remove()
            self._regions()

    def show_points(self, uv: np.ndarray, values: np.ndarray) -> None:
        """The measured points at S(u, v) + k e n, coloured by values (mm) at the current
        colour limit (uv (n, 2), values (n,))."""
        s = self.ws.part.surface
        u, v = uv[:, 0], uv[:, 1]
        X = displaced(s.evaluate(u, v), s.normals(u, v), values, self.exaggeration) * M_PER_MM
        if self._area is None:
            from cam.surface import surface_area

            self._area = surface_area(s)
        # Points about as large as their spacing (1.2 mm at most: the tracker's 175): a
        # dense scan stays readable, and a software renderer is not flooded with fragments.
        size = float(np.clip(0.8 * np.sqrt(self._area / max(len(uv), 1)), 0.05, 1.2))
        dense = len(uv) > 5000
        self._h["points"] = self.scene.add_point_cloud(
            "/cell/part/points",
            X.astype(np.float32),
            diverging_rgb(values, self.limit),
            point_size=size * M_PER_MM,
            point_shape="square" if dense else "circle",
            point_shading="flat" if dense else "gradient",
            precision="float32",
            visible=self.layers["points"],
        )

    def recolour(self, rgb: np.ndarray) -> None:
        """New colours (n, 3) uint8 for the same measured points."""
        with self._lock:
            self._h["points"].colors = rgb

    def _regions(self) -> None:
        for k in [k for k in self._h if k.startswith("region_label")]:
            self._h.pop(k)  # removed with their parent below
        if "regions" in self._h:
            self._h.pop("regions").remove()
        d = self.ws.diagnosis
        if d is None or not d.regions:
            return
        s = self.ws.part.surface
        segs, labels = [], []
        for r in d.regions:
            seg = region_outline(s, r["u"], r["v"])
            segs.append(seg)
            uc, vc = np.mean(r["u"]), np.mean(r["v"])
            c = (
                s.evaluate(np.array([uc]), np.array([vc]))[0]
                + 0.5 * s.normals(np.array([uc]), np.array([vc]))[0]
            )
            labels.append((c, f"R{len(labels) + 1}"))
        self._h["regions"] = self.scene.add_line_segments(
            "/cell/part/regions",
            np.concatenate(segs) * M_PER_MM,
            (20, 20, 20),
            thickness=3.0,
            thickness_units="screen",
            visible=self.layers["regions"],
        )
        for i, (c, text) in enumerate(labels):
            self._h[f"region_label_{i}"] = self.scene.add_label(
                f"/cell/part/regions/label_{i}",
                text,
                position=c * M_PER_MM,
                visible=self.layers["regions"],
            )

    # --- tool path, robot, frames ----------------------------------------------------

    def _program(self) -> None:
        ws = self.ws
        if ws.nominal is None or ws.program is None:
            return
        cl = ws.program.cl
        tips = cl.tip * M_PER_MM
        self._h["path"] = self.scene.add_line_segments(
            "/cell/part/path",
            np.stack([tips[:-1], tips[1:]], axis=1),
            (30, 30, 30),
            thickness=2.0,
            thickness_units="screen",
            visible=self.layers["path"],
        )
        L = ws.part.tool.flute_length
        idx = np.flatnonzero(cl.cutting)[::8]
        ax = np.stack([cl.tip[idx], cl.tip[idx] + L * cl.axis[idx]], axis=1) * M_PER_MM
        self._h["axes"] = self.scene.add_line_segments(
            "/cell/part/path/axes",
            ax,
            (235, 140, 30),
            thickness=1.0,
            thickness_units="screen",
            visible=self.layers["path"],
        )
        R = ws.part.tool.radius
        v, f = self._cyl
        # Tool frame: z out of the tool (spindle towards tip); the flutes fill z in [-L, 0].
        cutter = np.column_stack([v[:, 0] * R, v[:, 1] * R, (v[:, 2] - 1.0) * L]) * M_PER_MM
        self._tcp = ws.program.tcp_path()
        self._h["cutter"] = self.scene.add_mesh_simple(
            "/cell/part/cutter", cutter, f, color=(120, 125, 135), visible=self.layers["path"]
        )
        links = ws.cell.robot.nq + 1  # base to joint 1, ..., joint n to the flange
        n = links + (ws.cell.setup == "robot_holds_spindle")  # and the spindle
        colours = np.array([(240, 140, 20)] * links + [(150, 155, 165)] * (n - links))
        self._h["robot"] = self.scene.add_batched_meshes_simple(
            "/cell/robot/links",
            v,
            f,
            batched_wxyzs=np.tile([1.0, 0, 0, 0], (n, 1)),
            batched_positions=np.zeros((n, 3)),
            batched_scales=np.ones((n, 3)),
            batched_colors=colours,
            visible=self.layers["robot"],
        )
        self._h["flange"] = self.scene.add_frame(
            "/cell/robot/flange",
            axes_length=0.15,
            axes_radius=0.008,
            visible=self.layers["frames"],
        )
        self.set_time(self.time)

    def _sample(self) -> int:
        t = self.ws.program.t
        return int(np.clip(np.searchsorted(t, self.time), 0, t.size - 1))

    def set_time(self, t: float) -> None:
        """Move the robot, the flange frame and the cutter to time t (s) of the program."""
        with self._lock:
            self.time = float(t)
            ws = self.ws
            if ws.program is None or "robot" not in self._h or self._tcp is None:
                return
            i = self._sample()
            cell = ws.cell
            q = ws.program.q[i]
            P = joint_points(cell.robot, cell.T_world_base, q)
            T_wf = cell.T_world_base @ cell.robot.fk(q)
            a, b = P[:-1], P[1:]
            reach = max(np.linalg.norm(P - P[0], axis=1).max(), 1.0)
            radii = np.full(len(a), 0.035 * reach)
            if cell.setup == "robot_holds_spindle":
                top = T_wf @ cell.T_tool
                tip_top = top[:3, 3] - top[:3, 2] * ws.part.tool.flute_length
                a, b = np.vstack([a, P[-1]]), np.vstack([b, tip_top])
                radii = np.append(radii, 0.02 * reach)
            pos, wxyz, length = cylinder_instances(a * M_PER_MM, b * M_PER_MM)
            h = self._h["robot"]
            h.batched_positions = pos
            h.batched_wxyzs = wxyz
            h.batched_scales = np.column_stack([radii * M_PER_MM, radii * M_PER_MM, length])
            wxyz_f, pos_f = _to_m(T_wf)
            self._h["flange"].wxyz, self._h["flange"].position = wxyz_f, pos_f
            wxyz_c, pos_c = _to_m(self._tcp[i])
            self._h["cutter"].wxyz, self._h["cutter"].position = wxyz_c, pos_c
            if cell.setup == "robot_holds_part" and "part" in self._h:
                wxyz_p, pos_p = _to_m(self._T_world_part())
                self._h["part"].wxyz, self._h["part"].position = wxyz_p, pos_p

    def _frames(self) -> None:
        ws = self.ws
        if ws.cell is None:
            return
        self._labelled_frame("base", "robot base", ws.cell.T_world_base, 0.3, 0.012)
        T = None
        if ws.measurement is not None:
            # Where the alignment puts the tracker (T_world_part T_part_tracker).
            T = self._T_world_part() @ ws.measurement.T_part_tracker
        elif ws.world is not None:
            T = ws.world.tracker.T_world_tracker
        if T is None:
            return
        self._labelled_frame("tracker", "laser tracker", T, 0.25, 0.01)

    def _labelled_frame(
        self, key: str, text: str, T: np.ndarray, length: float, radius: float
    ) -> None:
        """The frame /cell/KEY at T (4x4, mm, world frame) with axes ``length`` and
        ``radius`` (m) and the label ``text``, in the frames layer."""
        wxyz, pos = _to_m(T)
        self._h[key] = self.scene.add_frame(
            f"/cell/{key}",
            axes_length=length,
            axes_radius=radius,
            wxyz=wxyz,
            position=pos,
            visible=self.layers["frames"],
        )
        self._h[f"{key}_label"] = self.scene.add_label(
            f"/cell/{key}/label", text, visible=self.layers["frames"]
        )

    def set_layer(self, layer: str, visible: bool) -> None:
        """Show or hide a layer (design, map, points, regions, path, robot, frames)."""
        with self._lock:
            self.layers[layer] = bool(visible)
            prefix = {
                "design": ("design",),
                "map": ("map",),
                "points": ("points",),
                "regions": ("region",),
                "path": ("path", "axes", "cutter"),
                "robot": ("robot",),
                "frames": ("part_axes", "part_label", "flange", "base", "tracker"),
                "floor": ("floor",),
            }[layer]
            for k, h in self._h.items():
                if k.startswith(prefix):
                    h.visible = bool(visible)

    # --- cameras ---------------------------------------------------------------------

    def part_view(self) -> tuple[np.ndarray, np.ndarray]:
        """(camera position, look-at) in m: in front of the part's outward side."""
        if self._grid is None:
            return np.array([0.5, -0.5, 0.5]), np.zeros(3)
        _, _, P, N = self._grid
        T = self._T_world_part()
        c = (T[:3, :3] @ P.mean(axis=0) + T[:3, 3]) * M_PER_MM
        n = T[:3, :3] @ N.mean(axis=0)
        n /= max(np.linalg.norm(n), 1e-12)
        size = np.ptp(P, axis=0).max() * M_PER_MM
        # From the outward side and a little below; the look-at point moves right so the
        # part sits in the middle of what the GUI panel on the right leaves free.
        eye = c + 1.1 * size * n - np.array([0, 0, 0.3 * size])
        right = np.cross(c - eye, [0.0, 0.0, 1.0])
        right /= max(np.linalg.norm(right), 1e-12)
        shift = 0.2 * size * right
        return eye + shift, c + shift

    def cell_view(self) -> tuple[np.ndarray, np.ndarray]:
        """(camera position, look-at) in m: the robot and the part together."""
        T = self._T_world_part()
        base = self.ws.cell.T_world_base[:3, 3] if self.ws.cell is not None else np.zeros(3)
        c = (base + T[:3, 3]) / 2 * M_PER_MM
        span = max(np.linalg.norm(T[:3, 3] - base) * M_PER_MM, 1.0)
        eye = c + np.array([0.6, -1.6, 0.9]) * span
        right = np.cross(c - eye, [0.0, 0.0, 1.0])
        shift = 0.25 * span * right / max(np.linalg.norm(right), 1e-12)  # clear of the panel
        return eye + shift, c + shift
