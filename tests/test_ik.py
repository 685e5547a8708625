"""Cells and inverse kinematics of flank paths."""

from __future__ import annotations

import numpy as np
import pytest

from cam import se3
from cam.errors import InputFileError
from cam.part import load_part
from cam.plan import plan_tool_path
from robotprog.cell import load_cell, tool_poses
from robotprog.ik import IKError, ik, solve_path
from tests.conftest import ROOT

CELL = ROOT / "samples" / "cells" / "kr210-flank.toml"


CELLS = sorted((ROOT / "samples" / "cells").glob("*.toml"))


@pytest.fixture(scope="module")
def cell():
    return load_cell(CELL)


@pytest.mark.slow
@pytest.mark.parametrize("cell_path", CELLS, ids=[p.stem for p in CELLS])
def test_flank_paths_of_every_sample_part_are_solved_exactly(cell_path, sample_part):
    cell = load_cell(cell_path)
    path = plan_tool_path(sample_part, check_grid=(20, 5))
    cl = path.cl
    res = solve_path(cell, cl.tip, cl.axis)
    assert res.feasible and res.status.max() == 0
    assert res.pos_error.max() < 1e-6  # mm
    assert res.rot_error.max() < 1e-8  # rad
    # FK of the joints gives back the CL poses in the part frame.
    T = cell.tool_in_part(cell.robot.fk_many(res.q))
    np.testing.assert_allclose(T[:, :3, 3], cl.tip, atol=1e-6)
    np.testing.assert_allclose(-T[:, :3, 2], cl.axis, atol=1e-8)
    # No configuration flips: along the cut (poses a millimetre or two and a degree or so
    # apart) no joint turns by more than 0.2 rad from one pose to the next.
    cut = slice(1, len(cl) - 1)
    assert np.linalg.norm(np.diff(cl.tip[cut], axis=0), axis=1).max() < 2.0
    assert np.abs(np.diff(res.q[cut], axis=0)).max() < 0.2
    assert np.all(res.q >= cell.robot.lower) and np.all(res.q <= cell.robot.upper)


def test_ik_round_trip_from_random_configurations(cell, rng):
    robot = cell.robot
    for _ in range(50):
        q_true = rng.uniform(robot.lower * 0.8, robot.upper * 0.8)
        T = robot.fk(q_true)
        q, ok, _ = ik(robot, T, q_true + rng.normal(0, 0.05, robot.nq))
        assert ok
        T_got = robot.fk(q)
        np.testing.assert_allclose(T_got[:3, 3], T[:3, 3], atol=1e-6)
        assert se3.rotation_angle(se3.invert(T_got) @ T) < 1e-8


@pytest.mark.slow
def test_unreachable_part_names_the_cl_indices(cell):
    import dataclasses

    far = dataclasses.replace(
        cell, T_part=se3.from_rotation_translation(np.eye(3), [6000.0, 0, 700])
    )
    cl = plan_tool_path(
        load_part(ROOT / "samples" / "xiong2020-blade" / "part.toml"), check_grid=(20, 5)
    ).cl
    with pytest.raises(IKError, match=r"CL indices .*\[0, "):
        solve_path(far, cl.tip, cl.axis)


def test_tool_poses_put_z_against_the_cl_axis_and_turn_by_phi(rng):
    tips = rng.normal(size=(20, 3)) * 50
    axes = rng.normal(size=(20, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    phi = rng.uniform(-np.pi, np.pi, 20)
    T = tool_poses(tips, axes, phi)
    T0 = tool_poses(tips, axes, np.zeros(20))
    R = T[:, :3, :3]
    np.testing.assert_allclose(
        np.einsum("kji,kjl->kil", R, R), np.tile(np.eye(3), (20, 1, 1)), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(T[:, :3, 2], -axes, atol=1e-12)
    np.testing.assert_allclose(T[:, :3, 3], tips)
    cos = np.einsum("ki,ki->k", T[:, :3, 0], T0[:, :3, 0])
    np.testing.assert_allclose(cos, np.cos(phi), atol=1e-12)


@pytest.mark.parametrize("setup", ["robot_holds_spindle", "robot_holds_part"])
def test_flange_targets_and_tool_in_part_are_inverse(cell, setup, rng):
    import dataclasses

    c = dataclasses.replace(
        cell,
        setup=setup,
        T_part=se3.exp_se3(rng.normal(size=6) * [100, 100, 100, 1, 1, 1]),
        T_tool=se3.exp_se3(rng.normal(size=6) * [100, 100, 100, 1, 1, 1]),
    )
    T = np.array([se3.exp_se3(rng.normal(size=6) * [50, 50, 50, 1, 1, 1]) for _ in range(5)])
    np.testing.assert_allclose(c.tool_in_part(c.flange_targets(T)), T, atol=1e-9)


@pytest.mark.parametrize(
    ("old", "new", "needle"),
    [
        ('setup = "robot_holds_spindle"', 'setup = "robot_on_rail"', "setup"),
        ("[part]", "[workpiece]", "unknown key"),
        ('units = "mm"', 'units = "m"', "units"),
        ("xyz = [1800.0, 0.0, 700.0]", "xyz = [1800.0, 0.0]", "part.xyz"),
    ],
)
def test_bad_cell_files(tmp_path, old, new, needle):
    text = CELL.read_text()
    assert old in text
    path = tmp_path / "cell.toml"
    path.write_text(
        text.replace(old, new).replace("../robots/", str(CELL.parent.parent / "robots") + "/")
    )
    with pytest.raises(InputFileError, match=needle):
        load_cell(path)


def test_stiffness_objective_chooses_stiffer_orientations(cell):
    import dataclasses

    from cam.distance import signed_distance

    # Synthetic joint stiffness (Nm/rad) with a compliant wrist: the sample robots carry one
    # value for all joints, under which the orientation matters less.
    robot = dataclasses.replace(cell.robot, stiffness=np.array([3e6, 4e6, 2e6, 5e5, 5e5, 3e5]))
    stiff_cell = dataclasses.replace(cell, robot=robot)
    part = load_part(ROOT / "samples" / "xiong2020-blade" / "part.toml")
    cl = plan_tool_path(part, check_grid=(20, 5)).cl
    normals = signed_distance(part.surface, cl.tip).normal
    a = solve_path(stiff_cell, cl.tip, cl.axis, normals, objective="clearance")
    b = solve_path(stiff_cell, cl.tip, cl.axis, normals, objective="stiffness")
    assert np.isfinite(b.stiffness).all()
    assert np.median(b.stiffness) >= np.median(a.stiffness) * 0.999
    # A force along the normal deflects the tool by F / k along it (k from J K^-1 J^T).
    q, n = b.q[10], normals[10] @ (np.linalg.inv(cell.T_world_base) @ cell.T_part)[:3, :3].T
    J = robot.jacobian(q)
    tau = J[:3].T @ (n * 100.0) / 1000.0  # 100 N along n: Nm (mm -> m)
    dx = J[:3] @ (tau / robot.stiffness)  # mm
    assert 100.0 / (n @ dx) == pytest.approx(b.stiffness[10], rel=1e-9)
    # Without joint stiffness the objective refuses, rather than quietly using another.
    unknown = dataclasses.replace(cell.robot, stiffness=np.full(6, np.nan))
    with pytest.raises(IKError, match="stiffness_nm_per_rad for every joint"):
        solve_path(
            dataclasses.replace(cell, robot=unknown),
            cl.tip,
            cl.axis,
            normals,
            objective="stiffness",
        )
