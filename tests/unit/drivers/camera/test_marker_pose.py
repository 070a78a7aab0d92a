"""Marker pose from rendered frames: accuracy, the corner-bias fix, ambiguity, quality gates, covariance."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from seedloc.drivers.camera.marker import (
    Detection,
    MarkerDetector,
    MarkerPose,
    MarkerSpec,
    PoseTracker,
    QualityGates,
    Refine,
    Transform,
)
from seedloc.drivers.camera.model import CameraModel
from seedloc.drivers.camera.render import Imaging, PlanarTarget, Renderer, marker_target
from seedloc.estimator.geometry import rotation_angle

SPEC = MarkerSpec()
FACING = np.diag([1.0, -1.0, -1.0])  # face frame of a marker facing the camera


@pytest.fixture(scope="module")
def camera() -> CameraModel:
    return CameraModel.default(640, 360)


@pytest.fixture(scope="module")
def renderer(camera: CameraModel) -> Renderer:
    return Renderer(camera, rng_seed=3)


@pytest.fixture(scope="module")
def target() -> PlanarTarget:
    return marker_target(SPEC.dictionary, SPEC.marker_id, SPEC.side_mm)


def _pose(tilt_deg: float, roll_deg: float, t: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Face pose tilted by tilt_deg about an in-plane axis from facing the line of sight."""
    tv = np.asarray(t, float)
    los = tv / np.linalg.norm(tv)
    # Rotate "facing along +z" onto "facing along the line of sight", then tilt about the image x axis.
    align = Rotation.align_vectors([los], [[0.0, 0.0, 1.0]])[0]
    r = (
        align
        * Rotation.from_euler("x", tilt_deg, degrees=True)
        * Rotation.from_matrix(FACING)
        * Rotation.from_euler("z", roll_deg, degrees=True)
    )
    return r.as_matrix(), tv


def _estimate(img: np.ndarray, camera: CameraModel, refine: Refine = Refine.EDGES) -> MarkerPose:
    det = MarkerDetector(SPEC.dictionary, [SPEC.marker_id], refine, camera)
    return PoseTracker(SPEC, camera).update(det.detect(img).get(SPEC.marker_id), 0)


def test_renderer_square_centroid_and_area() -> None:
    """Regression for compositing halos: a white square's centroid and area match its projection."""
    cam = CameraModel.default(320, 240, distorted=False)
    r = Renderer(cam, background=np.zeros((240, 320), np.uint8))
    square = PlanarTarget(np.full((128, 128), 255, np.uint8), 60.0)
    t = np.array([7.3, -4.1, 300.0])
    img = r.render([(square, FACING, t)], Imaging(blur_px=0.0, noise_dn=0.0))
    m = cv2.moments(img.astype(np.float32))
    centre = cam.project(np.zeros((1, 3)), FACING, t)[0]
    assert m["m10"] / m["m00"] == pytest.approx(centre[0], abs=0.02)
    assert m["m01"] / m["m00"] == pytest.approx(centre[1], abs=0.02)
    side_px = 60.0 * cam.K[0, 0] / 300.0
    assert m["m00"] / 255.0 == pytest.approx(side_px**2, rel=2e-3)


@pytest.mark.parametrize(
    ("z_mm", "tilt_deg", "roll_deg"),
    [(200.0, 0.0, 0.0), (300.0, 30.0, 20.0), (400.0, 15.0, 75.0), (400.0, 50.0, 130.0), (550.0, 40.0, 200.0)],
)
def test_pose_from_synthetic_frames(camera, renderer, target, z_mm, tilt_deg, roll_deg) -> None:
    r_true, t_true = _pose(tilt_deg, roll_deg, (0.15 * z_mm, -0.05 * z_mm, z_mm))
    img = renderer.render([(target, r_true, t_true)], Imaging(blur_px=0.9, noise_dn=2.0))
    mp = _estimate(img, camera)
    assert mp.accepted, mp.reasons
    assert "unrefined" not in mp.flags
    assert np.linalg.norm(mp.t_mm - t_true) < 0.5
    assert math.degrees(float(rotation_angle(mp.R, r_true))) < 0.5
    assert mp.view_deg == pytest.approx(tilt_deg, abs=1.0)
    assert mp.rms_px < 0.1


def test_edge_refinement_removes_the_blur_range_bias(camera, renderer, target) -> None:
    """SUBPIX corners of a blurred L-corner move inwards (range reads long); the edge fit does not."""
    r_true, t_true = _pose(20.0, 33.0, (20.0, 10.0, 450.0))
    img = renderer.render([(target, r_true, t_true)], Imaging(blur_px=1.8, noise_dn=0.0))
    rng_subpix = np.linalg.norm(_estimate(img, camera, Refine.SUBPIX).t_mm) - np.linalg.norm(t_true)
    rng_edges = np.linalg.norm(_estimate(img, camera, Refine.EDGES).t_mm) - np.linalg.norm(t_true)
    assert rng_subpix > 1.0  # the bias this refinement exists for
    assert abs(rng_edges) < 0.3


def _noisy_corners(camera, r, t, rng, sigma_px):
    c = camera.project(SPEC.object_points(), r, t)
    return c + rng.normal(0.0, sigma_px, c.shape)


def test_flip_prone_pose_is_resolved_by_the_previous_pose(camera) -> None:
    """A small, tilted marker: the two IPPE solutions fit about equally; the previous pose picks."""
    rng = np.random.default_rng(5)
    r_true, t_true = _pose(25.0, 10.0, (40.0, 20.0, 1400.0))
    gates = QualityGates(min_side_px=10.0, max_rms_px=2.0)
    free = PoseTracker(SPEC, camera, gates)
    tracked = PoseTracker(SPEC, camera, gates)
    lowest_error_flips = 0
    resolved = 0
    for k in range(40):
        c = _noisy_corners(camera, r_true, t_true, rng, 0.25)
        cands = free._candidates(c)
        # A flip lands about twice the tilt (50°) away; noise alone moves a 20 px marker by a few degrees.
        if math.degrees(float(rotation_angle(cands[0][0], r_true))) > 20.0:
            lowest_error_flips += 1
        # The prior: the truth as a 30 Hz hand-held motion model would predict it (within 2°).
        prior = Rotation.from_rotvec(np.deg2rad(2.0) * _unit(rng.normal(size=3))).as_matrix() @ r_true
        tracked._prior = (prior, k * 33_000_000)
        mp = tracked.update(Detection(0, c, True), k * 33_000_000 + 1)
        assert mp.R is not None
        if "ambiguity-resolved" in mp.flags:
            resolved += 1
        assert mp.accepted, mp.reasons
        assert math.degrees(float(rotation_angle(mp.R, r_true))) < 20.0
    assert lowest_error_flips > 0  # the configuration really is flip-prone
    assert resolved > 0


def test_ambiguous_pose_without_prior_is_refused(camera) -> None:
    rng = np.random.default_rng(8)
    r_true, t_true = _pose(25.0, 10.0, (40.0, 20.0, 1400.0))
    gates = QualityGates(min_side_px=10.0, max_rms_px=2.0)
    refused = 0
    for _ in range(20):
        tracker = PoseTracker(SPEC, camera, gates)
        mp = tracker.update(Detection(0, _noisy_corners(camera, r_true, t_true, rng, 0.25), True), 0)
        if "ambiguous" in mp.reasons:
            refused += 1
            assert not mp.accepted
    assert refused > 0


def test_edge_on_marker_is_rejected(camera, renderer, target) -> None:
    r_true, t_true = _pose(72.0, 30.0, (0.0, 0.0, 220.0))
    img = renderer.render([(target, r_true, t_true)], Imaging(blur_px=0.6, noise_dn=1.0))
    mp = _estimate(img, camera)
    assert mp.seen
    assert not mp.accepted
    assert "edge-on" in mp.reasons


def test_occluded_corner_is_rejected(camera, renderer, target) -> None:
    """A finger over one corner bends the outline: the quad is found but the pose does not fit."""
    r_true, t_true = _pose(20.0, 17.0, (10.0, 5.0, 250.0))
    h = SPEC.side_mm / 2
    finger = np.array(
        [[-1.5 * h, 1.5 * h, 0], [-0.8 * h, 1.5 * h, 0], [-0.8 * h, 0.8 * h, 0], [-1.5 * h, 0.8 * h, 0]]
    )
    poly = camera.project(finger, r_true, t_true)
    img = renderer.render([(target, r_true, t_true)], Imaging(), occluders=[(poly, 150)])
    mp = _estimate(img, camera)
    assert mp.seen
    assert not mp.accepted
    assert "reprojection" in mp.reasons


def test_marker_at_the_border_is_rejected(camera, renderer, target) -> None:
    # Corners 1-4 px from the left border: detected (minDistanceToBorder = 0) but too close to trust.
    r_true = FACING
    for x in np.arange(0.0, -200.0, -0.25):
        t_true = np.array([x, 0.0, 300.0])
        if camera.project(SPEC.object_points(), r_true, t_true)[:, 0].min() < 3.0:
            break
    img = renderer.render([(target, r_true, t_true)], Imaging(blur_px=0.6, noise_dn=1.0))
    mp = _estimate(img, camera)
    assert mp.seen
    assert "border" in mp.reasons


def test_no_marker_is_not_seen(camera, renderer) -> None:
    img = renderer.render([], Imaging())
    assert not _estimate(img, camera).seen


@pytest.mark.parametrize(("view_deg", "z_mm"), [(30.0, 450.0), (0.0, 400.0)])
def test_covariance_matches_the_scatter_of_poses(camera, view_deg: float, z_mm: float) -> None:
    """Σ = σ² (JᵀJ)⁻¹, σ from the running RMS, predicts the spread of poses from noisy corners: NEES ≈ 6.

    The frontal case (a 69 px marker) needs the rotation inflation: without it the NEES is about 12.
    """
    rng = np.random.default_rng(11)
    r_true, t_true = _pose(view_deg, 40.0, (30.0, -20.0, z_mm))
    tracker = PoseTracker(SPEC, camera, QualityGates(corner_sigma_px=0.02, max_rms_px=5.0))
    nees = []
    for k in range(300):
        mp = tracker.update(Detection(0, _noisy_corners(camera, r_true, t_true, rng, 0.3), True), k)
        assert mp.cov6 is not None
        assert mp.R is not None
        assert mp.t_mm is not None
        dtheta = Rotation.from_matrix(mp.R @ r_true.T).as_rotvec()
        e = np.r_[dtheta, mp.t_mm - t_true]
        nees.append(float(e @ np.linalg.solve(mp.cov6, e)))
    # After the running RMS has settled; a factor-2 slip in the σ estimate gives 3 or 12.
    assert 4.5 < float(np.mean(nees[30:])) < 8.0


def test_transform_compose_and_inverse_propagate_covariance() -> None:
    rng = np.random.default_rng(2)
    a = Transform(
        Rotation.random(random_state=1).as_matrix(), rng.normal(size=3) * 100, np.diag([1e-4] * 3 + [0.5] * 3)
    )
    b = Transform(
        Rotation.random(random_state=2).as_matrix(), rng.normal(size=3) * 100, np.diag([4e-4] * 3 + [0.2] * 3)
    )
    ident = a.compose(a.inverse())
    np.testing.assert_allclose(ident.R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(ident.t, 0.0, atol=1e-9)
    # Monte Carlo check of the first-order covariances of compose and inverse.
    n = 3000
    ea = rng.multivariate_normal(np.zeros(6), a.cov6, size=n)
    eb = rng.multivariate_normal(np.zeros(6), b.cov6, size=n)
    c, inv = a.compose(b), a.inverse()
    got_c, got_i = [], []
    for k in range(n):
        pa, pb = _perturbed(a, ea[k]), _perturbed(b, eb[k])
        ab, ai = pa.compose(pb), pa.inverse()
        got_c.append(np.r_[Rotation.from_matrix(ab.R @ c.R.T).as_rotvec(), ab.t - c.t])
        got_i.append(np.r_[Rotation.from_matrix(ai.R @ inv.R.T).as_rotvec(), ai.t - inv.t])
    for got, cov in ((np.asarray(got_c), c.cov6), (np.asarray(got_i), inv.cov6)):
        # Whitened by the predicted covariance, the samples must have unit covariance (all 6x6 entries,
        # so a wrong sign in a cross term fails too).
        w = np.linalg.inv(np.linalg.cholesky(cov))
        np.testing.assert_allclose(np.cov((got @ w.T).T), np.eye(6), atol=0.1)


def _perturbed(x: Transform, e: np.ndarray) -> Transform:
    return Transform(Rotation.from_rotvec(e[:3]).as_matrix() @ x.R, x.t + e[3:])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


@pytest.mark.parametrize("refine", [Refine.APRILTAG, Refine.SUBPIX])
def test_other_refinements_give_a_pose(camera, renderer, target, refine: Refine) -> None:
    r_true, t_true = _pose(30.0, 23.0, (15.0, -10.0, 300.0))
    img = renderer.render([(target, r_true, t_true)], Imaging(blur_px=0.8, noise_dn=2.0))
    mp = _estimate(img, camera, refine)
    assert mp.accepted, mp.reasons
    assert np.linalg.norm(mp.t_mm - t_true) < 2.0


def test_tracking_box_falls_back_to_the_whole_frame(camera, renderer, target) -> None:
    """The marker jumps far from last frame's box: it is still found (full-frame search)."""
    det = MarkerDetector(SPEC.dictionary, [SPEC.marker_id], Refine.EDGES, camera)
    for x in (-120.0, 120.0, -120.0):
        r_true, t_true = _pose(20.0, 10.0, (x, 0.0, 400.0))
        got = det.detect(renderer.render([(target, r_true, t_true)], Imaging()))
        assert SPEC.marker_id in got
        centre = camera.project(np.zeros((1, 3)), r_true, t_true)[0]
        assert np.linalg.norm(got[SPEC.marker_id].corners.mean(axis=0) - centre) < 1.0


def test_a_track_started_flipped_is_put_right_by_a_clear_image(camera) -> None:
    """The prior only judges candidates that fit as well as the track's noise allows."""
    rng = np.random.default_rng(9)
    # 1.1 m: the flipped pose fits at 0.27 px, inside the 0.3 px gate, the right one at 0.01 px.
    r_true, t_true = _pose(25.0, 10.0, (40.0, 20.0, 1100.0))
    gates = QualityGates(min_side_px=10.0)
    tracker = PoseTracker(SPEC, camera, gates)
    c = _noisy_corners(camera, r_true, t_true, rng, 0.02)
    cands = tracker._candidates(c)
    flipped = max(cands, key=lambda k: float(rotation_angle(k[0], r_true)))
    assert math.degrees(float(rotation_angle(flipped[0], r_true))) > 20.0
    assert flipped[2] > 5 * cands[0][2]  # the image clearly prefers the right pose
    assert flipped[2] < gates.max_rms_px  # yet the flipped one passes the plain gate
    tracker._prior = (flipped[0], 0)  # a track that (somehow) started on the flipped pose
    tracker._rms2 = cands[0][2] ** 2
    mp = tracker.update(Detection(0, c, True), 1)
    assert mp.accepted
    assert math.degrees(float(rotation_angle(mp.R, r_true))) < 5.0


def test_unrefined_corners_get_a_wider_covariance(camera) -> None:
    r_true, t_true = _pose(30.0, 40.0, (30.0, -20.0, 450.0))
    c = _noisy_corners(camera, r_true, t_true, np.random.default_rng(1), 0.02)
    refined = PoseTracker(SPEC, camera).update(Detection(0, c, True), 0)
    unrefined = PoseTracker(SPEC, camera).update(Detection(0, c, False), 0)
    assert "unrefined" in unrefined.flags
    assert unrefined.cov6 is not None
    assert refined.cov6 is not None
    # σ 0.3 px instead of the ~0.02 px the residuals show: variances (0.3 / 0.02)² ≈ 200× larger.
    assert np.trace(unrefined.cov6[3:, 3:]) > 50 * np.trace(refined.cov6[3:, 3:])
