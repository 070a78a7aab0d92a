import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from seedloc.estimator import geometry as g

quats = arrays(np.float64, 4, elements=st.floats(-1, 1)).filter(lambda q: np.linalg.norm(q) > 0.1)
vecs = arrays(np.float64, 3, elements=st.floats(-100, 100))


@given(quats)
def test_quaternion_matrix_round_trip(q):
    qn = g.normalize_quat(q)
    r = g.quat_to_matrix(qn)
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-9)
    assert np.isclose(np.linalg.det(r), 1.0)
    back = g.matrix_to_quat(r)
    assert np.allclose(back, qn, atol=1e-7) or np.allclose(back, -qn, atol=1e-7)  # q and -q: one rotation


@given(quats, quats)
def test_quaternion_product_is_matrix_product(a, b):
    ra, rb = g.quat_to_matrix(a), g.quat_to_matrix(b)
    assert np.allclose(
        g.quat_to_matrix(g.quat_multiply(g.normalize_quat(a), g.normalize_quat(b))), ra @ rb, atol=1e-9
    )


def test_zero_quaternion_is_an_error():
    with pytest.raises(ValueError, match="zero"):
        g.normalize_quat([0, 0, 0, 0])


@settings(max_examples=50)
@given(quats, vecs, st.integers(0, 2**31 - 1))
def test_registration_recovers_a_random_transform(q, t, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(8, 3)) * 50
    r = g.quat_to_matrix(q)
    y = x @ r.T + t
    r_est, t_est = g.register_rigid(x, y)
    assert np.allclose(r_est, r, atol=1e-8)
    assert np.allclose(t_est, t, atol=1e-6)


def test_registration_never_returns_a_reflection_for_planar_points():
    rng = np.random.default_rng(1)
    x = np.c_[rng.normal(size=(6, 2)), np.zeros(6)]
    y = x * np.array([1, 1, -1]) + rng.normal(scale=0.01, size=(6, 3))  # mirror-like, noisy
    r, _ = g.register_rigid(x, y)
    assert np.isclose(np.linalg.det(r), 1.0)


@given(quats, st.integers(1, 20))
def test_rotation_means_of_identical_rotations(q, n):
    r = g.quat_to_matrix(q)
    rs = np.repeat(r[None], n, axis=0)
    assert np.allclose(g.chordal_mean(rs), r, atol=1e-9)
    assert np.allclose(g.l1_rotation_mean(rs), r, atol=1e-7)


def test_l1_mean_resists_outlier_rotations():
    rng = np.random.default_rng(0)
    truth = g.rotvec_to_matrix(np.array([0.2, -0.1, 0.3]))
    good = [g.rotvec_to_matrix(rng.normal(scale=np.deg2rad(1), size=3)) @ truth for _ in range(27)]
    bad = [g.rotvec_to_matrix(rng.normal(size=3)) for _ in range(3)]
    rs = np.array(good + bad)
    err_l1 = np.degrees(g.rotation_angle(g.l1_rotation_mean(rs), truth))
    err_l2 = np.degrees(g.rotation_angle(g.chordal_mean(rs), truth))
    assert err_l1 < 1.0
    assert err_l1 < err_l2


@given(quats)
def test_single_quaternion_fast_path_matches(q):
    assert np.allclose(g.quat_to_matrix_one(q), g.quat_to_matrix(q), atol=1e-12)
