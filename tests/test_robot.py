"""Robot models: Pinocchio chains from MDH tables and URDF against independent references."""

from __future__ import annotations

import math
import re

import numpy as np
import pinocchio as pin
import pytest

from cam.errors import InputFileError
from robotprog.robot import load_robot, mdh_to_urdf
from tests.conftest import ROOT

ROBOTS = sorted((ROOT / "samples" / "robots").glob("*.toml"))
KR6 = ROOT / "samples" / "robots" / "kuka-kr6-2.toml"

# The path-accuracy paper's Table I, as read in the project's digest (lengths in m).
L0, L1, L2, L3, L4, LE = 0.675, 0.26, 0.68, 0.035, 0.67, 0.115


def _kr6_reference(q: np.ndarray) -> np.ndarray:
    """FK of the KR 6-2 written directly from the table, independent of robotprog:
    each row is RotX(alpha) TransX(a) RotZ(theta) TransZ(d)."""

    def rx(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])

    def rz(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def tx(x):
        T = np.eye(4)
        T[0, 3] = x
        return T

    def tz(z):
        T = np.eye(4)
        T[2, 3] = z
        return T

    rows = [  # theta, d, a, alpha
        (-q[0], L0, 0.0, 0.0),
        (q[1], 0.0, L1, -math.pi / 2),
        (q[2] - math.pi / 2, 0.0, L2, 0.0),
        (-q[3], L4, -L3, -math.pi / 2),
        (q[4], 0.0, 0.0, math.pi / 2),
        (-q[5] + math.pi, LE, 0.0, -math.pi / 2),
    ]
    T = np.eye(4)
    for theta, d, a, alpha in rows:
        T = T @ rx(alpha) @ tx(a) @ rz(theta) @ tz(d)
    return T


def test_kr6_fk_matches_the_papers_table(rng):
    robot = load_robot(KR6)
    Q = rng.uniform(robot.lower, robot.upper, (1000, 6))
    T = robot.fk_many(Q)
    ref = np.array([_kr6_reference(q) for q in Q])
    np.testing.assert_allclose(T[:, :3, :3], ref[:, :3, :3], atol=1e-12)
    np.testing.assert_allclose(T[:, :3, 3] / 1000.0, ref[:, :3, 3], atol=1e-9)  # m


def test_kr6_drawing_pose():
    # The paper draws the frames at q2 = -pi/2, q3 = pi/2: upper arm up, forearm forward,
    # tool flange facing forward at x = l1 + l4 + lE, z = l0 + l2 - l3.
    T = load_robot(KR6).fk(np.array([0, -math.pi / 2, math.pi / 2, 0, 0, 0]))
    np.testing.assert_allclose(
        T[:3, 3], [1000 * (L1 + L4 + LE), 0, 1000 * (L0 + L2 - L3)], atol=1e-9
    )
    np.testing.assert_allclose(T[:3, 2], [1, 0, 0], atol=1e-12)


@pytest.mark.parametrize("path", ROBOTS, ids=[p.stem for p in ROBOTS])
def test_jacobian_against_finite_differences(path, rng):
    robot = load_robot(path)
    for q in rng.uniform(robot.lower, robot.upper, (20, robot.nq)):
        J = robot.jacobian(q)
        h = 1e-7
        for i in range(robot.nq):
            dq = np.zeros(robot.nq)
            dq[i] = h
            Tp, Tm = robot.fk(q + dq), robot.fk(q - dq)
            v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
            dR = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ robot.fk(q)[:3, :3].T
            w = np.array([dR[2, 1], dR[0, 2], dR[1, 0]])
            np.testing.assert_allclose(J[:3, i], v, atol=1e-4)  # mm / rad
            np.testing.assert_allclose(J[3:, i], w, atol=1e-7)


@pytest.mark.parametrize("path", ROBOTS, ids=[p.stem for p in ROBOTS])
def test_every_robot_file_carries_limits_and_sources(path):
    robot = load_robot(path)
    assert robot.nq == 6
    assert np.all(robot.upper > robot.lower) and np.all(robot.velocity > 0)
    text = path.read_text().lower()
    assert "source" in text  # every number's origin is named in the file's comments


def test_urdf_export_reads_back_through_pinocchios_parser(tmp_path, rng):
    robot = load_robot(KR6)
    urdf = tmp_path / "kr6.urdf"
    urdf.write_text(mdh_to_urdf(list(robot.mdh), "kr6", robot.lower, robot.upper, robot.velocity))
    model = pin.buildModelFromUrdf(str(urdf))
    assert model.nq == 6
    np.testing.assert_allclose(model.lowerPositionLimit, robot.lower)
    data = model.createData()
    for q in rng.uniform(robot.lower, robot.upper, (50, 6)):
        pin.forwardKinematics(model, data, q)
        T = data.oMi[6].homogeneous.copy()
        T[:3, 3] *= 1000
        np.testing.assert_allclose(T, robot.fk(q), atol=1e-9)
    # And robomill's own URDF route gives the same robot.
    spec = tmp_path / "kr6-urdf.toml"
    joints = "".join(
        f'\n[[joint]]\nname = "A{i + 1}"\nlower_deg = {math.degrees(lo)}\n'
        f"upper_deg = {math.degrees(hi)}\nvelocity_deg_s = {math.degrees(v)}\n"
        for i, (lo, hi, v) in enumerate(zip(robot.lower, robot.upper, robot.velocity, strict=True))
    )
    spec.write_text(
        'format = "robomill-robot"\nversion = 1\nname = "kr6"\nlength_unit = "m"\n'
        'kinematics = "urdf"\nurdf = "kr6.urdf"\nflange_frame = "link6"\n' + joints
    )
    via_urdf = load_robot(spec)
    q = rng.uniform(robot.lower, robot.upper, 6)
    np.testing.assert_allclose(via_urdf.fk(q), robot.fk(q), atol=1e-9)


@pytest.mark.parametrize(
    ("old", "new", "needle"),
    [
        ('length_unit = "m"', 'length_unit = "inch"', "length_unit"),
        ("sign = -1", "sign = 2", "joint[0].sign: must be 1 or -1"),
        ('kinematics = "mdh"', 'kinematics = "dh"', 'must be "mdh" or "urdf"'),
        ("velocity_deg_s", "speed_deg_s", "unknown key"),
    ],
)
def test_bad_robot_files(tmp_path, old, new, needle):
    text = KR6.read_text()
    assert old in text
    path = tmp_path / "robot.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(InputFileError, match=re.escape(needle)) as info:
        load_robot(path)
    assert str(path) in str(info.value)


def _mh50_reference(q: np.ndarray) -> np.ndarray:
    """FK of the MH50 chain as ROS-Industrial's mh50_macro.xacro writes it (joint origins
    m, axes), composed here with Rodrigues' formula, independent of Pinocchio; flange
    0.175 m along link 6's x, z out of it."""
    origins = [(0, 0, 0.540), (0.145, 0, 0), (0, 0, 0.870), (1.025, 0, 0.210), (0, 0, 0), (0, 0, 0)]
    axes = [(0, 0, 1), (0, 1, 0), (0, -1, 0), (-1, 0, 0), (0, -1, 0), (-1, 0, 0)]
    T = np.eye(4)
    for o, a, qi in zip(origins, axes, q, strict=True):
        k = np.array(a, float)
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + math.sin(qi) * K + (1 - math.cos(qi)) * K @ K
        step = np.eye(4)
        step[:3, 3], step[:3, :3] = o, R
        T = T @ step
    F = np.eye(4)
    F[:3, 3] = (0.175, 0, 0)
    F[:3, :3] = pin.rpy.rpyToMatrix(math.pi, -math.pi / 2, 0)
    return T @ F


def test_mh80_fk_matches_the_mh50_chain_it_is_estimated_from(rng):
    robot = load_robot(ROOT / "samples" / "robots" / "yaskawa-mh80.toml")
    Q = rng.uniform(robot.lower, robot.upper, (500, 6))
    T = robot.fk_many(Q)
    ref = np.array([_mh50_reference(q) for q in Q])
    np.testing.assert_allclose(T[:, :3, :3], ref[:, :3, :3], atol=1e-6)
    np.testing.assert_allclose(T[:, :3, 3] / 1000.0, ref[:, :3, 3], atol=1e-9)
    # The reach the MH50 and MH80 are sold with: 2.061 m from axis 1 to the wrist point.
    assert 0.145 + 0.870 + math.hypot(1.025, 0.210) == pytest.approx(2.061, abs=5e-4)
