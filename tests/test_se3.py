"""SE(3) helpers against Pinocchio's exp6/log6 and algebraic identities."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cam import se3

twists = arrays(np.float64, 6, elements=st.floats(-3.0, 3.0))


@given(xi=twists)
def test_exp_matches_pinocchio(xi):
    np.testing.assert_allclose(se3.exp_se3(xi), pin.exp6(pin.Motion(xi)).homogeneous, atol=1e-12)


@given(xi=twists)
def test_log_inverts_exp(xi):
    T = se3.exp_se3(xi)
    np.testing.assert_allclose(se3.exp_se3(se3.log_se3(T)), T, atol=1e-10)
    np.testing.assert_allclose(se3.log_se3(T), pin.log6(pin.SE3(T)).vector, atol=1e-8)


def test_batched_exp_log_and_relative_twists_match_pinocchio_row_by_row(rng):
    xi = rng.uniform(-3, 3, (200, 6))
    xi[:5, 3:] *= 1e-10  # below the small-angle switch
    xi[5:10, 3:] *= 3.1 / np.linalg.norm(xi[5:10, 3:], axis=1, keepdims=True)  # near pi
    # The scalar forms are these with one row: the reference is Pinocchio's, row by row.
    T = np.array([pin.exp6(pin.Motion(x)).homogeneous for x in xi])
    np.testing.assert_allclose(se3.exp_se3_many(xi), T, atol=1e-12)
    want = np.array([pin.log6(pin.SE3(t)).vector for t in T])
    np.testing.assert_allclose(se3.log_se3_many(T), want, rtol=1e-9, atol=1e-9)
    Tb = T[::-1]
    pairs = zip(T, Tb, strict=True)
    want = np.array([pin.log6(pin.SE3(a @ se3.invert(b))).vector for a, b in pairs])
    np.testing.assert_allclose(se3.relative_twists(T, Tb), want, atol=1e-8)


@given(a=twists, b=twists)
def test_invert_and_adjoint(a, b):
    T = se3.exp_se3(a)
    np.testing.assert_allclose(se3.invert(T) @ T, np.eye(4), atol=1e-12)
    # Ad(T) xi is the twist of T exp(xi) T^-1.
    small = 1e-4 * b
    lhs = T @ se3.exp_se3(small) @ se3.invert(T)
    np.testing.assert_allclose(lhs, se3.exp_se3(se3.adjoint(T) @ small), atol=1e-9)
    np.testing.assert_allclose(se3.adjoint(T), pin.SE3(T).action, atol=1e-12)


def test_small_twist_moves_points_by_v_plus_w_cross_p(rng):
    P = rng.normal(size=(20, 3)) * 100
    xi = rng.normal(size=6) * 1e-7
    moved = se3.apply(se3.exp_se3(xi), P)
    # Second-order terms are ~|w|^2 |p| = 1e-12 mm; subtraction rounding is ~1e-14 * 100.
    np.testing.assert_allclose(moved - P, xi[:3] + np.cross(xi[3:], P), rtol=0, atol=1e-10)


def test_frame_chain_reads_by_eye(rng):
    T_world_base = se3.exp_se3(rng.normal(size=6))
    T_base_tool = se3.exp_se3(rng.normal(size=6))
    p_tool = rng.normal(size=(5, 3))
    p_world = se3.apply(T_world_base @ T_base_tool, p_tool)
    np.testing.assert_allclose(p_world, se3.apply(T_world_base, se3.apply(T_base_tool, p_tool)))
    assert np.isclose(se3.rotation_angle(se3.exp_se3([0, 0, 0, 0, 0, 0.3])), 0.3)
