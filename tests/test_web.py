"""The browser UI without a browser: the workspace's actions, the viser server and its GUI
handles, colours, geometry of the scene.

The diagnosis (``compensation.diagnose``) is written elsewhere; :class:`FakeBackend` is a
test double with its interface: a model is a set of named smooth error shapes over (u, v)
(an offset, tilts, a twist, a bow), fitted by least squares to the measured errors, and the
candidates are the shapes not in the model ranked by BIC. The synthetic part carries a
known error field (offset + tilt along u), so the ranking and the residuals have a truth.
"""

from __future__ import annotations

import socket
import time
import tomllib
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from cam import se3
from cam.errors import InputFileError
from cam.part import load_part
from metrology.points import PointSet, write_points
from metrology.tracker import sampling_grid
from web.colors import MISSING_RGB, colour_bar_image, colour_limit, diverging_rgb
from web.files import NONE, is_points_file, list_data_files
from web.scene import (
    cylinder_instances,
    displaced,
    grid_faces,
    interpolate_on_grid,
    joint_points,
    region_outline,
    surface_grid,
)
from web.state import Workspace

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "samples"
PART = SAMPLES / "xiong2020-blade" / "part.toml"
CELL = SAMPLES / "cells" / "kr210-flank.toml"

# --- the diagnosis test double ---------------------------------------------------------

SHAPES = {
    "offset": (lambda u, v: np.ones_like(u), "the whole surface moved along its normal"),
    "tilt_u": (lambda u, v: u - 0.5, "an error growing along the path (drift, wear)"),
    "tilt_v": (lambda u, v: v - 0.5, "an error growing along the ruling (tool bending)"),
    "twist": (lambda u, v: (u - 0.5) * (v - 0.5), "a twist of the surface"),
    "bow_u": (lambda u, v: (u - 0.5) ** 2 - 1 / 12, "a bow along the path"),
}


@dataclass(frozen=True)
class FakeModel:
    effects: tuple[str, ...]

    def with_effect(self, name: str) -> FakeModel:
        if name not in SHAPES or name in self.effects:
            raise ValueError(f"cannot add {name!r}")
        return FakeModel((*self.effects, name))

    def without_effect(self, name: str) -> FakeModel:
        return FakeModel(tuple(e for e in self.effects if e != name))


@dataclass(frozen=True, eq=False)
class FakeCandidate:
    """The fields of a diagnosis candidate the UI reads."""

    name: str
    explanation: str
    params: dict
    bic: float
    rms_after: float
    z_after: float
    share: float


@dataclass(frozen=True, eq=False)
class FakeDiagnosis:
    model: FakeModel
    uv: np.ndarray
    xyz: np.ndarray
    measured: np.ndarray
    predicted: np.ndarray
    residual: np.ndarray
    rms: float
    max_abs: float
    fit_percent: float
    moran_z: float
    z_critical: float
    regions: tuple[dict, ...]
    candidates: tuple[FakeCandidate, ...]
    verdict: str


def _fit(u, v, e, names):
    """Least-squares fit of the shapes ``names``: (coefficients, standard errors, residual)."""
    if not names:
        return np.zeros(0), np.zeros(0), e.copy()
    X = np.column_stack([SHAPES[n][0](u, v) for n in names])
    c, *_ = np.linalg.lstsq(X, e, rcond=None)
    r = e - X @ c
    dof = max(e.size - len(names), 1)
    cov = np.linalg.pinv(X.T @ X) * (r @ r) / dof
    return c, np.sqrt(np.diag(cov)), r


class FakeBackend:
    """``load_model`` and ``diagnose`` with the interface of compensation.diagnose."""

    def __init__(self) -> None:
        self.calls = 0

    def load_model(self, path):
        text = Path(path).read_text()
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise InputFileError(path, "", f"not valid TOML: {exc}") from None
        effects = tuple(data.get("effects", ()))
        for e in effects:
            if e not in SHAPES:
                raise InputFileError(path, "effects", f"unknown effect {e!r}", 1)
        return FakeModel(effects)

    def diagnose(self, part, cell, points, model, *, candidates=None, progress=None):
        from metrology.moran import inverse_distance_weights, moran_residuals
        from metrology.report import measure

        self.calls += 1
        if progress:
            progress("measuring")
        m = measure(part, points, max_patches=4)
        ok = m.valid
        u, v, e, xyz = m.u[ok], m.v[ok], m.error[ok], m.centres[ok]
        w = inverse_distance_weights(xyz)
        n = e.size

        def z_of(names, r):
            X = np.column_stack([np.ones(n)] + [SHAPES[k][0](u, v) for k in names])
            return float(moran_residuals(r - r.mean(), w, X).z)

        r = _fit(u, v, e, model.effects)[2]
        rms = float(np.sqrt(np.mean(r**2)))
        cands = []
        for name in candidates or [k for k in SHAPES if k not in model.effects]:
            names = (*model.effects, name)
            c, s, r2 = _fit(u, v, e, names)
            rss = float(r2 @ r2)
            cands.append(
                FakeCandidate(
                    name=name,
                    explanation=SHAPES[name][1],
                    params={"amplitude_mm": (c[-1], c[-1] - 1.96 * s[-1], c[-1] + 1.96 * s[-1])},
                    bic=n * np.log(rss / n) + len(names) * np.log(n),
                    rms_after=float(np.sqrt(rss / n)),
                    z_after=z_of(names, r2),
                    share=1.0 - rss / max(float(r @ r), 1e-30),
                )
            )
        cands.sort(key=lambda c: c.bic)
        # Regions: the cells of a 3 x 2 split of the probed box whose mean residual is
        # beyond three standard errors.
        regions = []
        sigma = float(np.std(r))
        ue = np.linspace(u.min(), u.max(), 4)
        ve = np.linspace(v.min(), v.max(), 3)
        for i in range(3):
            for j in range(2):
                inside = (u >= ue[i]) & (u <= ue[i + 1]) & (v >= ve[j]) & (v <= ve[j + 1])
                if inside.sum() >= 3 and abs(r[inside].mean()) > 3 * sigma / np.sqrt(inside.sum()):
                    regions.append(
                        {
                            "u": (float(ue[i]), float(ue[i + 1])),
                            "v": (float(ve[j]), float(ve[j + 1])),
                            "mean_mm": float(r[inside].mean()),
                            "text": f"cell u{i} v{j}",
                        }
                    )
        z = z_of(model.effects, r)
        verdict = f"the model misses {cands[0].name}" if cands and z > 2.33 else "the model fits"
        if progress:
            progress(1.0)
        return FakeDiagnosis(
            model,
            np.column_stack([u, v]),
            xyz,
            e,
            e - r,
            r,
            rms,
            float(np.abs(r).max()),
            100.0 * (1.0 - float(r @ r) / max(float(e @ e), 1e-30)),
            z,
            2.33,
            tuple(regions),
            tuple(cands),
            verdict,
        )


# --- synthetic measured points with a known error field --------------------------------

TRUE_OFFSET, TRUE_TILT = -0.12, 0.08  # mm: e(u, v) = offset + tilt (u - 0.5)
NOISE = 0.004  # mm per axis
T_TRACKER_PART = se3.from_rotation_translation(
    np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), [1500.0, -800.0, 300.0]
)


def true_error(u, v):
    return TRUE_OFFSET + TRUE_TILT * (u - 0.5)


def synthetic_points(part, seed: int = 7, n_u: int = 25, n_v: int = 7) -> PointSet:
    """Ball centres (tracker frame) of probings of ``part`` machined with the error field
    :func:`true_error`, plus 8 points on each datum face, with seeded noise."""
    rng = np.random.default_rng(seed)
    s, r = part.surface, 3.0
    u, v = sampling_grid(s, n_u, n_v)
    n = s.normals(u, v)
    surf = s.evaluate(u, v) + (true_error(u, v) + r)[:, None] * n
    feats, pts = ["surface"] * len(u), [surf]
    for d in part.datums:
        a = np.cross(d.normal, [1.0, 0, 0] if abs(d.normal[0]) < 0.9 else [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(d.normal, a)
        ang = np.linspace(0, 2 * np.pi, 8, endpoint=False)
        ring = d.point + 4.0 * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b)
        pts.append(ring + r * d.normal)
        feats += [f"datum_{d.name}"] * 8
    P = np.vstack(pts) + rng.normal(0, NOISE, (sum(len(p) for p in pts), 3))
    labels = [f"P{i:03d}" for i in range(len(P))]
    return PointSet(
        tuple(labels),
        tuple(feats),
        se3.apply(T_TRACKER_PART, P),
        np.full(len(P), np.nan),
        "tracker",
        r,
    )


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A data folder: the synthetic points, a model with the offset only, a broken part
    and a broken point file."""
    d = tmp_path_factory.mktemp("data")
    part = load_part(PART)
    write_points(d / "measured" / "blade.csv", synthetic_points(part))
    (d / "models").mkdir()
    (d / "models" / "offset.toml").write_text('effects = ["offset"]\n')
    (d / "broken").mkdir()
    (d / "broken" / "part.toml").write_text(
        PART.read_text().replace("degree = 3", "degree = [3", 1)
    )
    bad = (d / "measured" / "blade.csv").read_text().splitlines()
    bad[7] = bad[7].split(",", 2)[0] + ",surface,nan,1,2,"
    (d / "measured" / "nan.csv").write_text("\n".join(bad) + "\n")
    return d


def _workspace(data, tmp_path, **kw) -> Workspace:
    return Workspace([SAMPLES, data], tmp_path / "out", background=False, **kw)


@pytest.fixture(scope="module")
def loaded(data, tmp_path_factory):
    """A workspace with the synthetic measurement and the offset-only model."""
    backend = FakeBackend()
    ws = Workspace(
        [SAMPLES, data], tmp_path_factory.mktemp("out"), diagnosis=backend, background=False
    )
    ok = ws.load(
        part="samples/xiong2020-blade/part.toml",
        cell="samples/cells/kr210-flank.toml",
        points=f"{data.name}/measured/blade.csv",
        model=f"{data.name}/models/offset.toml",
    )
    assert ok, ws.error
    return ws, backend


# --- colours ----------------------------------------------------------------------------


def test_diverging_colours_against_matplotlib():
    import matplotlib
    from matplotlib.colors import Normalize

    rng = np.random.default_rng(3)
    x = rng.uniform(-0.3, 0.3, 1000)
    lim = 0.2
    ref = matplotlib.colormaps["RdBu_r"](Normalize(-lim, lim)(np.clip(x, -lim, lim)))[:, :3]
    got = diverging_rgb(x, lim) / 255.0
    # A 511-entry table against the continuous map: within one table step of colour.
    assert np.abs(got - ref).max() < 0.02
    zero = diverging_rgb(np.array([0.0]), lim)[0]
    assert zero.min() > 240  # centred on zero: white
    red, blue = diverging_rgb(np.array([lim, -lim]), lim)
    assert red[0] > red[2] and blue[2] > blue[0]  # undercut red, gouge blue
    assert np.array_equal(diverging_rgb(np.array([np.nan]), lim)[0], MISSING_RGB)
    assert colour_limit(np.array([0.01, -0.03, np.nan]), 0.05) == 0.05
    assert colour_limit(np.array([0.01, -0.3]), 0.05) == pytest.approx(0.3)


def test_colour_bar_image_shows_the_band():
    img = colour_bar_image(0.2, 0.05, "measured error", width=400, height=120)
    assert img.shape == (120, 400, 3) and img.dtype == np.uint8
    # The bar's middle row runs from blue through white to red.
    row = img[int(0.45 * 120) :, :, :][: int(0.2 * 120)].mean(axis=0)
    left, right = row[40], row[360]
    assert left[2] > left[0] and right[0] > right[2]


# --- scene geometry ---------------------------------------------------------------------


def test_cylinder_instances_point_along_their_segments():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(50, 3))
    b = a + rng.normal(size=(50, 3))
    b[0] = a[0] - [0, 0, 2.0]  # antiparallel to +z
    b[1] = a[1] + [0, 0, 1.5]  # along +z
    pos, wxyz, length = cylinder_instances(a, b)
    from scipy.spatial.transform import Rotation

    z = Rotation.from_quat(wxyz[:, [1, 2, 3, 0]]).apply([0.0, 0.0, 1.0])
    d = b - a
    assert np.allclose(length, np.linalg.norm(d, axis=1))
    assert np.allclose(z * length[:, None], d, atol=1e-12)
    assert np.allclose(pos, a)


def test_joint_points_end_at_the_flange():
    from robotprog.cell import load_cell

    cell = load_cell(CELL)
    q = np.array([0.3, -1.2, 1.0, 0.2, 0.7, -0.4])
    P = joint_points(cell.robot, cell.T_world_base, q)
    T = cell.T_world_base @ cell.robot.fk(q)
    assert P.shape == (cell.robot.nq + 2, 3)
    assert np.allclose(P[-1], T[:3, 3], atol=1e-9)
    assert np.allclose(P[0], cell.T_world_base[:3, 3])
    # Joint 2 of the KR 210 sits 0.645 m up and 0.33 m out from the base (its URDF).
    assert np.linalg.norm(P[2] - P[0]) == pytest.approx(np.hypot(645.0, 330.0), abs=1e-6)


def test_surface_grid_maps_and_outlines():
    part = load_part(PART)
    U, V, P, N = surface_grid(part.surface, 11, 5)
    assert P.shape == (55, 3) and grid_faces(11, 5).shape == (2 * 10 * 4, 3)
    assert np.allclose(np.linalg.norm(N, axis=1), 1.0)
    X = displaced(P, N, np.full(55, 0.1), 10.0)
    assert np.allclose(np.einsum("ij,ij->i", X - P, N), 1.0)
    # Linear interpolation reproduces a linear field inside the hull, NaN outside.
    rng = np.random.default_rng(2)
    uv = rng.uniform(0.2, 0.8, (200, 2))
    vals = 0.3 * uv[:, 0] - 0.1 * uv[:, 1]
    got = interpolate_on_grid(uv, vals, U, V)
    inside = np.isfinite(got)
    assert inside.any() and not inside.all()
    assert np.allclose(got[inside], 0.3 * U[inside] - 0.1 * V[inside], atol=1e-12)
    assert not np.isfinite(got[(U < 0.15) | (U > 0.85)]).any()
    seg = region_outline(part.surface, (0.2, 0.4), (0.3, 0.7), n=8)
    assert seg.shape == (32, 2, 3)
    assert np.allclose(seg[0, 0], seg[-1, 1])  # a closed loop
    corner = part.surface.evaluate(np.array([0.2]), np.array([0.3]))[0]
    assert np.linalg.norm(seg[0, 0] - corner) == pytest.approx(0.05, abs=1e-9)


# --- files ------------------------------------------------------------------------------


def test_data_files_are_listed_by_kind(data):
    files = list_data_files([SAMPLES, data])
    names = {k: {p.name for p in v} for k, v in files.items()}
    assert {p.parent.name for p in files["part"]} >= {
        "xiong2020-blade",
        "twisted-blade",
        "cylinder-section",
        "broken",
    }
    # samples/papers/xiong2020/cell.toml: the paper's cell is a cell file like the others
    assert names["cell"] == {"kr210-flank.toml", "irb2400-holds-part.toml", "cell.toml"}
    assert "default.toml" in names["world"] and "offset.toml" in names["model"]
    assert names["points"] == {"blade.csv", "nan.csv"}
    assert not any(p.suffix == ".urdf" for v in files.values() for p in v)
    assert is_points_file(data / "measured" / "blade.csv")
    assert not is_points_file(SAMPLES / "cells" / "kr210-flank.toml")


def test_only_listed_files_are_opened(data, tmp_path):
    ws = _workspace(data, tmp_path)
    assert "samples/xiong2020-blade/part.toml" in ws.choices("part")
    assert ws.choices("points")[0] == NONE
    # A typed path outside the lists is refused with a message, never read.
    assert not ws.load(part="/etc/passwd")
    assert "not one of the part files" in ws.error and ws.part is None
    with pytest.raises(InputFileError):
        ws.resolve("cell", str(CELL))  # the full path is not a listed name


# --- actions ----------------------------------------------------------------------------


def test_bad_files_give_a_message_not_an_exception(data, tmp_path):
    ws = _workspace(data, tmp_path, diagnosis=FakeBackend())
    assert not ws.load(part=f"{data.name}/broken/part.toml", cell="samples/cells/kr210-flank.toml")
    assert "broken/part.toml:" in ws.error and "not valid TOML" in ws.error
    assert ws.part is None and not ws.busy and ws.status.startswith("stopped")
    ok = ws.load(part="samples/xiong2020-blade/part.toml", points=f"{data.name}/measured/nan.csv")
    assert not ok
    assert "nan.csv:8" in ws.error and "NaN" in ws.error
    assert ws.part is not None and ws.measurement is None


def test_measurement_recovers_the_injected_field(loaded):
    ws, _ = loaded
    m = ws.measurement
    e_true = true_error(m.u[m.valid], m.v[m.valid])
    # Errors in the datum frame: the injected field, up to the probing noise and the
    # datum-plane fit's error.
    assert np.abs(m.error[m.valid] - e_true).mean() < 0.01
    assert str(m.alignment.status) == "SUCCESS"
    assert ws.iterations[0].measured_mean_abs == pytest.approx(np.abs(m.error[m.valid]).mean())
    assert ws.program is not None and ws.program.q.shape[1] == 6
    maps = ws.maps()
    assert set(maps) == {"measured", "systematic", "predicted", "residual"}
    _, meas = maps["measured"]
    _, pred = maps["predicted"]
    _, res = maps["residual"]
    assert np.allclose(meas - pred, res)


def test_add_and_remove_effects_refit(loaded):
    ws, backend = loaded
    d0 = ws.diagnosis
    assert ws.model.effects == ("offset",)
    # The truth is offset + tilt along u: the best candidate is tilt_u, and adding it
    # leaves only the probing noise (about NOISE along the normal, plus alignment).
    assert d0.candidates[0].name == "tilt_u"
    assert d0.rms > 3 * NOISE
    calls = backend.calls
    assert ws.add_effect("tilt_u")
    assert ws.model.effects == ("offset", "tilt_u") and backend.calls == calls + 1
    assert ws.diagnosis.rms < 0.5 * d0.rms and ws.diagnosis.rms < 2.5 * NOISE
    assert [h[0] for h in ws.effect_history][-1] == "+ tilt_u"
    assert len(ws.effect_history) == 2
    # Adding twice is refused with a message; removing brings the first fit back.
    assert not ws.add_effect("tilt_u") and "already in the model" in ws.error
    assert ws.remove_effect("tilt_u")
    assert ws.model.effects == ("offset",)
    assert ws.diagnosis.rms == pytest.approx(d0.rms, rel=1e-9)
    assert len(ws.effect_history) == 3 and ws.error is None


def test_diagnosis_is_optional(data, tmp_path, monkeypatch):
    import builtins

    real = builtins.__import__

    def no_diagnose(name, *a, **kw):
        if name == "compensation.diagnose":
            raise ModuleNotFoundError("no module", name="compensation.diagnose")
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_diagnose)
    ws = _workspace(data, tmp_path)
    ok, why = ws.diagnosis_available
    assert not ok and "not installed" in why
    assert not ws.load(
        part="samples/xiong2020-blade/part.toml",
        cell="samples/cells/kr210-flank.toml",
        model=f"{data.name}/models/offset.toml",
    )
    assert "not installed" in ws.error and ws.program is not None


def test_compensate_and_export_without_a_world(loaded):
    ws, _ = loaded
    assert ws.compensate()
    it = ws.iterations[-1]
    assert it.index == 1 and it.measured_mean_abs is None
    # The mirror of a smooth measured field: the predicted error is far below the
    # measured one (the field is what the compensation removes).
    assert it.predicted_mean_abs < 0.25 * ws.iterations[0].measured_mean_abs
    assert not ws.compensate() and "measurement of the recut part" in ws.error
    files = ws.export()
    assert ws.error is None, ws.error
    names = {p.name for p in files}
    assert {"compensated_cl.csv", "joints.csv", "report.md", "iterations.csv"} <= names
    assert all(p.exists() and p.stat().st_size > 0 for p in files)
    from cam.cl import read_cl

    cl = read_cl(next(p for p in files if p.name == "compensated_cl.csv"))
    assert np.allclose(cl.tip, ws.pending[0].path.cl.tip, atol=1e-6)


def test_a_workspace_used_as_a_library_guards_its_output_folder(data, tmp_path):
    """Without ``robomill ui`` around it, a workspace still refuses an output folder that
    holds a file robomill did not write (and leaves that file alone)."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    ws = Workspace([SAMPLES, data], out, diagnosis=FakeBackend(), background=False)
    assert ws.load(
        part="samples/xiong2020-blade/part.toml",
        cell="samples/cells/kr210-flank.toml",
        points=f"{data.name}/measured/blade.csv",
    ), ws.error
    assert ws.compensate(), ws.error
    assert ws.export() == []
    assert "robomill did not write" in ws.error and "notes.txt" in ws.error
    assert (out / "notes.txt").read_text() == "mine\n"
    assert sorted(p.name for p in out.iterdir()) == [".robomill.lock", "notes.txt"]
    (out / "notes.txt").unlink()
    files = ws.export()
    assert ws.error is None and files, ws.error
    assert all(p.is_relative_to(out) for p in files)


# --- the server -------------------------------------------------------------------------


def _port_is_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def test_server_binds_loopback_and_renders_the_state(loaded):
    from web.app import RobomillUI

    ws, _ = loaded
    ui = RobomillUI(ws, port=0)
    try:
        port = ui.port
        assert ui.server.get_host() == "127.0.0.1" and port > 0
        assert ui.url == f"http://127.0.0.1:{port}/"
        # The page itself comes from viser's wheel, over loopback.
        with urllib.request.urlopen(ui.url, timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read(4096).lower()
        p = ui.panels
        assert p.rms_plot is None  # no plotly script for the page until there is data
        assert set(p.files) == {"part", "cell", "points", "model", "world"}
        # Render everything the workspace holds, as a load would.
        ws._notify(
            "files", "part", "cell", "program", "measurement", "model", "diagnosis", "iterations"
        )
        for h in (
            p.load_button,
            p.colour_bar,
            p.rms_plot,
            p.iteration_plot,
            p.histogram,
            p.compensate,
            p.export,
            p.timeline,
            p.exaggeration,
            p.map,
        ):
            assert h is not None
        assert p.timeline.max == pytest.approx(ws.program.t[-1])
        assert p.files["points"].value.endswith("measured/blade.csv")
        buttons = set(p._effect_buttons)
        assert "remove:offset" in buttons
        assert {f"add:{c.name}" for c in ws.diagnosis.candidates} <= buttons
        assert len(p.rms_plot.figure.data[0].y) == len(ws.effect_history)
        assert ui.view.limit >= ws.tolerance
        ui.view.set_time(1.0)
        assert np.allclose(
            ui.view._h["cutter"].position * 1000, ws.program.tcp_path()[250][:3, 3], atol=1e-3
        )
        ui.panels.set_camera("Cell")
        assert ui.view.layers["floor"] and p.layers["floor"].value
        # The timeline plays in real time and pauses.
        p.toggle_play()
        time.sleep(0.6)
        p.toggle_play()
        assert 0.3 < p.timeline.value < 1.5  # 0.6 s of real time from 0 (loaded machine)
        assert ui.view.time == pytest.approx(p.timeline.value)  # the slider moved the robot
    finally:
        ui.stop()
    deadline = time.time() + 5
    while not _port_is_free(port) and time.time() < deadline:
        time.sleep(0.1)
    assert _port_is_free(port)


@pytest.mark.slow
def test_sample_world_is_simulated_and_one_iteration_helps(tmp_path):
    """The sample without any file: the default world's cut is simulated and measured in
    the background; one compensation iteration recuts and lowers the truth error (the
    loop's first step: 386 -> about 46 um mean |e|)."""
    from web.app import start_ui

    ui = start_ui(port=0, out_dir=tmp_path, diagnosis=FakeBackend())
    ws = ui.workspace
    try:
        deadline = time.time() + 60
        while (ws.measurement is None or ws.busy) and time.time() < deadline and not ws.error:
            time.sleep(0.2)
        assert ws.error is None and ws.measurement is not None
        assert ws.simulation is not None and ws.points_file.exists()
        first = ws.iterations[0]
        assert first.truth_mean_abs == pytest.approx(0.386, abs=0.02)
        ws.submit("compensate").result(timeout=60)
        assert ws.error is None, ws.error
        second = ws.iterations[1]
        assert second.truth_mean_abs < 0.25 * first.truth_mean_abs
        assert second.measured_mean_abs < 0.25 * first.measured_mean_abs
        assert ws.choices("points")[1:] and any("iteration_1" in c for c in ws.choices("points"))
    finally:
        ui.stop()


def test_a_failed_reload_leaves_nothing_stale(loaded, data):
    from web.app import RobomillUI

    ws, _ = loaded
    ui = RobomillUI(ws, port=0)
    try:
        ws._notify("part", "cell", "program", "measurement", "diagnosis", "model")
        assert "design" in ui.view._h and "robot" in ui.view._h
        assert not ws.load(part=f"{data.name}/broken/part.toml")
        assert ws.part is None and ws.measurement is None and ws.diagnosis is None
        assert ws.maps() == {}
        # The scene dropped the old part and robot; the panels say why.
        assert not any(
            h.name.startswith(("/cell/part", "/cell/robot")) for h in ui.view._h.values()
        )
        assert ui.panels.error.visible and "broken/part.toml" in ui.panels.error.content
        assert ws.load(part="samples/xiong2020-blade/part.toml")
        assert ws.measurement is not None and "design" in ui.view._h
    finally:
        ui.stop()


def test_robomill_ui_command_serves_and_stops(tmp_path):
    """``robomill ui`` prints its URL, serves the page and releases the port on SIGTERM."""
    import re
    import shutil
    import signal
    import subprocess
    import sys

    exe = shutil.which("robomill", path=str(Path(sys.executable).parent))
    proc = subprocess.Popen(
        [exe, "ui", "--port", "0", "-o", str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        line = ""
        for line in proc.stdout:
            if "robomill ui:" in line:
                break
        m = re.search(r"http://127\.0\.0\.1:(\d+)/", line)
        assert m, line
        port = int(m.group(1))
        with urllib.request.urlopen(m.group(0), timeout=10) as r:
            assert r.status == 200
    finally:
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=30)
        proc.stdout.close()
    assert code == 0
    assert _port_is_free(port)


# --- effect selection with the real diagnosis (coarse dexels, a 20 ms cycle) ------------

SELECT_DEXELS = (100, 15)  # the coarse grid of tests/test_diagnose.py
SELECT_WORLD = """format = "robomill-world"
version = 1
name = "{name}"
seed = {seed}

[[effect]]
type = "CuttingForce"

[[effect]]
type = "JointCompliance"     # the robot file's nominal 1/K, as samples/models/nominal.toml
c1 = 1.52e-7
c2 = 1.52e-7
c3 = 1.52e-7
c4 = 1.52e-7
c5 = 1.52e-7
c6 = 1.52e-7

[[effect]]
type = "ToolBending"
scale = 1.0
{hidden}
[[effect]]
type = "PathRepeatability"
sigma = 0.005

[tracker]
xyz = [2500.0, -1500.0, 400.0]
rpy_deg = [0.0, 0.0, 135.0]
outlier_rate = 0.0

[sampling]
n_u = 25
n_v = 7
datum_points = 48
dexels_u = {du}
dexels_v = {dv}
"""
TWO_HIDDEN = """
[[effect]]
type = "SpindleRunout"
hidden = true
runout = 0.08

[[effect]]
type = "SpindleTilt"
hidden = true
ax = 4e-3
ay = -3e-3
"""


def coarse_backend():
    """compensation.diagnose with every diagnosis on the coarse dexel grid and the
    candidates of two steps (tests/test_diagnose.py, ``two_step``: the tool frame's error
    would explain the hidden tilt with runout at once); ``selections`` keeps the keyword
    arguments of each ``select_effects`` call."""
    from functools import partial
    from types import SimpleNamespace

    import compensation.diagnose as cd
    from tests.test_diagnose import setup, two_step

    cands = two_step(setup()[3])

    def select_effects(*args, **kw):
        backend.selections.append(kw)
        return cd.select_effects(*args, dexels=SELECT_DEXELS, candidates=cands, **kw)

    backend = SimpleNamespace(
        load_model=cd.load_model,
        diagnose=partial(cd.diagnose, dexels=SELECT_DEXELS, candidates=cands),
        select_effects=select_effects,
        SELECT_STEPS=cd.SELECT_STEPS,
        selections=[],
    )
    return backend


@pytest.fixture(scope="module")
def select_data(tmp_path_factory):
    """A data folder: the kr210-flank cell with a 20 ms controller cycle (a fifth of the
    samples, as in tests/test_diagnose.py), a world with runout and tilt hidden from the
    nominal model and a control world with nothing hidden."""
    d = tmp_path_factory.mktemp("select")
    robot = (CELL.parent / "../robots/kuka-kr210-r3100-2.toml").resolve()
    cell = CELL.read_text().replace('"../robots/kuka-kr210-r3100-2.toml"', f'"{robot}"')
    cell = cell.replace("controller_cycle_s = 0.004", "controller_cycle_s = 0.02")
    (d / "cells").mkdir()
    (d / "cells" / "coarse.toml").write_text(cell)
    (d / "worlds").mkdir()
    du, dv = SELECT_DEXELS
    for name, seed, hidden in (("two-hidden", 9, TWO_HIDDEN), ("control", 777, "")):
        text = SELECT_WORLD.format(name=name, seed=seed, hidden=hidden, du=du, dv=dv)
        (d / "worlds" / f"{name}.toml").write_text(text)
    return d


def _selecting(select_data, tmp_path, world: str):
    """(workspace, its backend) with the nominal model and the cut of ``world`` measured."""
    backend = coarse_backend()
    ws = Workspace([SAMPLES, select_data], tmp_path / "out", diagnosis=backend, background=False)
    ok = ws.load(
        part="samples/xiong2020-blade/part.toml",
        cell=f"{select_data.name}/cells/coarse.toml",
        world=f"{select_data.name}/worlds/{world}.toml",
        model="samples/models/nominal.toml",
    )
    assert ok, ws.error
    assert ws.cell.cycle == 0.02 and ws.simulation is not None
    return ws, backend


def test_select_effects_finds_two_hidden_effects_as_the_cli_does(select_data, tmp_path):
    from itertools import pairwise

    from compensation.diagnose import select_effects
    from tests.test_diagnose import two_step
    from web.panels import diagnosis_markdown

    ws, backend = _selecting(select_data, tmp_path, "two-hidden")
    model0, history0 = ws.model, list(ws.effect_history)
    first = ws.diagnosis.proposed  # the effect the diagnosis of the model proposes
    assert len(history0) == 1 and ws.selection is None and first in ("SpindleRunout", "SpindleTilt")
    assert ws.select_effects(), ws.error
    # What the workspace knows goes to the backend: the program that cut the part, the
    # measurement made (selection's own defaults happen to give the same numbers here).
    (kw,) = backend.selections
    assert kw["program"] is ws.program and kw["measurement"] is ws.measurement
    assert set(ws.model.effects) - set(model0.effects) == {"SpindleRunout", "SpindleTilt"}
    assert ws.diagnosis.model is ws.model and not ws.diagnosis.systematic
    # One history point per step, in the order of the steps, the RMS falling.
    new = ws.effect_history[len(history0) :]
    assert ws.effect_history[: len(history0)] == history0
    assert {h[0] for h in new} == {"+ SpindleRunout", "+ SpindleTilt"} and len(new) == 2
    assert new[0][0] == f"+ {first}"
    rms = [history0[-1][1]] + [h[1] for h in new]
    assert all(b < a for a, b in pairwise(rms))
    assert rms[-1] < 0.2 * rms[0]
    assert ws.effect_history[-1][1] == ws.diagnosis.rms
    assert ws.selection.stopped == "the residual is at the floor" and not ws.notes
    # The reference: the CLI's selection called directly on the same inputs.
    ref = select_effects(
        ws.part,
        ws.cell,
        ws.points,
        model0,
        program=ws.program,
        measurement=ws.measurement,
        dexels=SELECT_DEXELS,
        candidates=two_step(model0),
    )
    assert [h[0] for h in new] == [f"+ {a}" for a in ref.added]
    assert ws.diagnosis.rms == pytest.approx(ref.steps[-1].rms, rel=0, abs=1e-9)
    text = diagnosis_markdown(ws.diagnosis, ws.model, ws.selection)
    assert "**Effect selection**" in text and f"| + {ref.added[0]} |" in text
    # Another change of the model is no longer a selection.
    assert ws.remove_effect("SpindleTilt") and ws.selection is None


def test_select_effects_adds_nothing_to_a_control(select_data, tmp_path):
    from web.panels import diagnosis_markdown

    ws, _ = _selecting(select_data, tmp_path, "control")
    model0, history0 = ws.model, list(ws.effect_history)
    assert ws.select_effects(), ws.error
    assert ws.model.effects == model0.effects and ws.effect_history == history0
    assert ws.notes == ("selection added nothing: the residual is at the floor",)
    assert ws.selection.added_nothing and ws.status == "ready"
    text = diagnosis_markdown(ws.diagnosis, ws.model, ws.selection)
    assert "The selection added nothing: the residual is at the floor." in text


def test_select_effects_needs_a_model_and_a_measurement(data, tmp_path):
    from web.app import RobomillUI

    ws = _workspace(data, tmp_path, diagnosis=FakeBackend())
    assert ws.load(
        part="samples/xiong2020-blade/part.toml",
        cell="samples/cells/kr210-flank.toml",
        points=f"{data.name}/measured/blade.csv",
    ), ws.error
    ui = RobomillUI(ws, port=0)
    try:
        button = ui.panels.select_effects
        ws._notify("status")
        assert button.disabled  # no model
        assert not ws.select_effects() and "load a model first" in ws.error
        assert ws.load(model=f"{data.name}/models/offset.toml"), ws.error
        assert not button.disabled
        # A backend without a selection says so instead of failing.
        assert not ws.select_effects() and "no effect selection" in ws.error
        assert ws.load(points=NONE)
        assert ws.measurement is None and button.disabled
    finally:
        ui.stop()


def test_selection_path_names_drops_and_why_it_stopped():
    """A selection's steps as the history names them, on stand-in diagnoses: an effect
    added ("+"), one dropped by the backward check ("-"), and the reason it stopped."""
    from types import SimpleNamespace

    from web.pipeline import selection_of

    def step(effects, rms, systematic=True, proposed=None):
        return SimpleNamespace(
            model=FakeModel(effects), rms=rms, systematic=systematic, proposed=proposed
        )

    steps = (
        step(("offset",), 0.3, proposed="tilt_u"),
        step(("offset", "tilt_u"), 0.2, proposed="twist"),
        step(("offset", "tilt_u", "twist"), 0.1, proposed="bow_u"),
        step(("offset", "twist"), 0.1, proposed="tilt_u"),
    )
    refit = SimpleNamespace(steps=steps, added=("tilt_u", "twist", "drop tilt_u"))
    sel = selection_of(refit)
    assert sel.path == (
        ("model: offset", 0.3),
        ("+ tilt_u", 0.2),
        ("+ twist", 0.1),
        ("- tilt_u", 0.1),
    )
    assert sel.stopped == "tilt_u, proposed again, was dropped before" and not sel.added_nothing
    floor = selection_of(SimpleNamespace(steps=(step((), 0.01, systematic=False),), added=()))
    assert floor.added_nothing and floor.stopped == "the residual is at the floor"
    assert floor.path == (("model: no effects", 0.01),)
    none = selection_of(SimpleNamespace(steps=(step((), 0.2),), added=()))
    assert none.stopped == "no candidate effect explains the residual"
    most = selection_of(SimpleNamespace(steps=steps[:3], added=("tilt_u", "twist")), 2)
    assert most.stopped == "it added the most effects a selection adds (2)"
