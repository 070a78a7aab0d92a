"""Camera benchmark: marker-pose accuracy on synthetic frames, per-frame cost on one core, pose flips, and
the seed accuracy of a whole camera-based acquisition against the Cramér–Rao bound.

    .venv/bin/python -m benchmarks.camera [--frames 20] [--quick] [--jpeg 85] [--refine edges]

1. Accuracy: 1280×720 default camera (70° HFOV, mild barrel distortion), 60 mm marker on a white plate,
   range 20–80 cm × viewing angle 0–60° (angle between the marker normal and the line of sight), random
   roll and image position, blur σ 0.8 px × U(0.7, 1.3), noise 2 DN, optional JPEG. Every frame is
   estimated on its own (no previous pose). Median and p95 of the position and rotation errors.
2. Cost: detection + pose per frame at 1280×720 on one core (cv2.setNumThreads(1)), MJPG decode included
   when --jpeg is set, on a moving marker so the tracked-box path runs as it does live; the marker-lost
   path (full-frame search) separately. Sustained fps = frames / processing time.
3. Flips: slow hand-like motion at 40–100 cm and 20–40° tilt, poses with the previous pose; a flip is a
   rotation error above 10°.
4. Acquisition: the S2 scene (camera ~40 cm from the seed) with the probe kept within 35° of the vertical
   so the marker faces the camera, rendered at 15 fps for 120 s, poses from the full device pipeline,
   distances from the scene's probe model, seed solved by `estimator.solve.localize` with the pose
   covariances; error against the CRLB of that acquisition.
Figures depend on the machine; nothing here is asserted.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import replace

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from seedloc.drivers.camera.marker import MarkerDetector, MarkerSpec, PoseTracker, QualityGates, Refine
from seedloc.drivers.camera.model import CameraModel
from seedloc.drivers.camera.render import Imaging, Renderer, marker_target
from seedloc.drivers.camera.source import CameraDevice, Frame, SyntheticOptions, SyntheticSource
from seedloc.drivers.scene import Scene, scenario
from seedloc.estimator import quality
from seedloc.estimator.geometry import matrix_to_quat, rotation_angle
from seedloc.estimator.samples import PoseSample
from seedloc.estimator.solve import SolveOptions, localize
from seedloc.estimator.sync import DistanceTrack, PoseTrack, pair_at_poses

FACING = np.diag([1.0, -1.0, -1.0])
SPEC = MarkerSpec()


def _face_pose(view_deg: float, roll_deg: float, t: np.ndarray, axis_angle: float) -> np.ndarray:
    """Face pose at t, tilted view_deg from the line of sight about an in-plane axis at axis_angle (rad)."""
    los = t / np.linalg.norm(t)
    align = Rotation.align_vectors([los], [[0.0, 0.0, 1.0]])[0]
    tilt = Rotation.from_rotvec(
        np.deg2rad(view_deg) * np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0])
    )
    return (
        align * tilt * Rotation.from_matrix(FACING) * Rotation.from_euler("z", roll_deg, degrees=True)
    ).as_matrix()


def _random_position(rng: np.random.Generator, cam: CameraModel, z: float) -> np.ndarray:
    """Marker centre uniform over the part of the image where a 90 mm plate stays fully visible."""
    f = cam.K[0, 0]
    half_w = (cam.width / 2 - 0.75 * 90 * f / z) * z / f
    half_h = (cam.height / 2 - 0.75 * 90 * f / z) * z / f
    return np.array([rng.uniform(-1, 1) * max(half_w, 0), rng.uniform(-1, 1) * max(half_h, 0), z])


def _pct(a: list[float], q: float) -> float:
    return float(np.percentile(a, q)) if a else math.nan


def accuracy(frames: int, jpeg: int, refine: Refine, quick: bool) -> None:
    cam = CameraModel.default()
    renderer = Renderer(cam)
    target = marker_target(SPEC.dictionary, SPEC.marker_id, SPEC.side_mm)
    rng = np.random.default_rng(2026)
    dists = [200, 400, 600, 800] if quick else [200, 300, 400, 500, 600, 700, 800]
    views = [0, 30, 60] if quick else [0, 15, 30, 45, 60]
    print(
        f"\n### Single-frame accuracy, refine={refine.value}, {frames} frames a cell, JPEG {jpeg or 'off'}\n"
    )
    print("Cell: position error median / p95 (mm); rotation error median / p95 (°); [accepted/frames]\n")
    print("| range \\ view | " + " | ".join(f"{v}°" for v in views) + " |")
    print("|---" * (len(views) + 1) + "|")
    for z in dists:
        cells = []
        for v in views:
            pos, rot, acc = [], [], 0
            for _ in range(frames):
                t = _random_position(rng, cam, float(z))
                r = _face_pose(float(v), float(rng.uniform(0, 360)), t, float(rng.uniform(0, 2 * np.pi)))
                imaging = Imaging(blur_px=0.8 * float(rng.uniform(0.7, 1.3)), noise_dn=2.0, jpeg_quality=jpeg)
                img = renderer.render([(target, r, t)], imaging)
                det = MarkerDetector(SPEC.dictionary, [SPEC.marker_id], refine, cam)
                mp = PoseTracker(SPEC, cam).update(det.detect(img).get(SPEC.marker_id), 0)
                if mp.accepted and mp.t_mm is not None and mp.R is not None:
                    acc += 1
                    pos.append(float(np.linalg.norm(mp.t_mm - t)))
                    rot.append(math.degrees(float(rotation_angle(mp.R, r))))
            cells.append(
                f"{_pct(pos, 50):.3f} / {_pct(pos, 95):.3f} mm; {_pct(rot, 50):.3f} / {_pct(rot, 95):.3f}° [{acc}/{frames}]"
            )
        print(f"| {z / 10:.0f} cm | " + " | ".join(cells) + " |")


def _moving_frames(n: int, z0: float, jpeg: int) -> tuple[list[np.ndarray | bytes], CameraModel]:
    cam = CameraModel.default()
    renderer = Renderer(cam)
    target = marker_target(SPEC.dictionary, SPEC.marker_id, SPEC.side_mm)
    out: list[np.ndarray | bytes] = []
    for k in range(n):
        s = k / 30.0
        t = np.array([120 * math.sin(0.7 * s), 60 * math.sin(0.9 * s + 1), z0 + 80 * math.sin(0.5 * s)])
        r = _face_pose(25 + 15 * math.sin(0.6 * s), 30 * s, t, 0.4 * s)
        img = renderer.render([(target, r, t)], Imaging(blur_px=0.8, noise_dn=2.0))
        if jpeg:
            _, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, jpeg])
            out.append(buf.tobytes())
        else:
            out.append(img)
    return out, cam


def cost(jpeg: int, refine: Refine, quick: bool) -> None:
    cv2.setNumThreads(1)
    n = 90 if quick else 300
    print(f"\n### Per-frame cost at 1280×720, one core (cv2.setNumThreads(1)), refine={refine.value}\n")
    print("| case | median ms | p99 ms | sustained fps |")
    print("|---|---|---|---|")
    for z0, label in ((300.0, "tracked, 22–38 cm"), (550.0, "tracked, 47–63 cm")):
        frames, cam = _moving_frames(n, z0, jpeg)
        det = MarkerDetector(SPEC.dictionary, [SPEC.marker_id], refine, cam)
        tracker = PoseTracker(SPEC, cam)
        times = []
        t_all = time.perf_counter()
        for k, f in enumerate(frames):
            t0 = time.perf_counter()
            gray = (
                cv2.imdecode(np.frombuffer(f, np.uint8), cv2.IMREAD_GRAYSCALE) if isinstance(f, bytes) else f
            )
            tracker.update(det.detect(gray).get(SPEC.marker_id), k * 33_333_333)
            times.append(1e3 * (time.perf_counter() - t0))
        total = time.perf_counter() - t_all
        what = " (+ MJPG decode)" if jpeg else ""
        print(
            f"| {label}{what} | {np.median(times):.2f} | {np.percentile(times, 99):.2f} | {len(frames) / total:.0f} |"
        )
        # Marker lost: every frame searched in full (a fresh detector has no box to look in).
        times = []
        for k, f in enumerate(frames[: n // 3]):
            t0 = time.perf_counter()
            gray = (
                cv2.imdecode(np.frombuffer(f, np.uint8), cv2.IMREAD_GRAYSCALE) if isinstance(f, bytes) else f
            )
            d = MarkerDetector(SPEC.dictionary, [SPEC.marker_id], refine, cam)
            tracker.update(d.detect(gray).get(SPEC.marker_id), k * 33_333_333)
            times.append(1e3 * (time.perf_counter() - t0))
        print(
            f"| full-frame search{what}, {label.split(', ')[1]} | {np.median(times):.2f} | {np.percentile(times, 99):.2f} | {1e3 / np.mean(times):.0f} |"
        )
    cv2.setNumThreads(-1)


def flips(quick: bool, far: bool = False) -> None:
    cam = CameraModel.default()
    renderer = Renderer(cam, rng_seed=5)
    target = marker_target(SPEC.dictionary, SPEC.marker_id, SPEC.side_mm)
    print("\n### Pose flips with the previous pose (rotation error > 10°), 1280×720, 60 frames a cell\n")
    print("| range | tilt 20° | tilt 30° | tilt 40° |")
    print("|---|---|---|---|")
    ranges = [400, 600, 800, 1000] if not quick else [600, 1000]
    if far:
        ranges += [1500, 2000]
    for z in ranges:
        cells = []
        for tilt in (20, 30, 40):
            # Beyond 1 m the size gate (40 px) refuses everything; lift it there to see the ambiguity logic.
            gates = QualityGates(min_side_px=15.0) if z > 1000 else QualityGates()
            tracker = PoseTracker(SPEC, cam, gates)
            det = MarkerDetector(SPEC.dictionary, [SPEC.marker_id], Refine.EDGES, cam)
            n_flip = n_ok = n_rej = 0
            for k in range(60):
                s = k / 30.0
                t = np.array([40 * math.sin(0.8 * s), 30 * math.cos(0.6 * s), z + 20 * math.sin(s)])
                r = _face_pose(tilt + 3 * math.sin(1.3 * s), 20 + 10 * s, t, 1.0 + 0.3 * s)
                img = renderer.render([(target, r, t)], Imaging(blur_px=1.0, noise_dn=5.0, jpeg_quality=85))
                mp = tracker.update(det.detect(img).get(SPEC.marker_id), round(k * 33.3e6))
                if not mp.accepted or mp.R is None:
                    n_rej += 1
                    continue
                n_ok += 1
                if math.degrees(float(rotation_angle(mp.R, r))) > 10.0:
                    n_flip += 1
            cells.append(f"{n_flip} flips / {n_ok} accepted ({n_rej} refused)")
        print(f"| {z / 10:.0f} cm{' (size gate 15 px)' if z > 1000 else ''} | " + " | ".join(cells) + " |")


def _camera_poses(scene: Scene, duration: float, fps: float) -> tuple[PoseTrack, dict[str, int], int, float]:
    """The probe's poses from the synthetic camera's frames through the camera pipeline, as fast as it
    renders: (poses, the device's counts, frames, seconds taken)."""
    cam = CameraModel.default()
    src = SyntheticSource(scene, cam, SPEC, None, SyntheticOptions(fps=fps, pace="fast"), epoch_ns=0)
    dev = CameraDevice("camera+synthetic://benchmark", src, SPEC)
    src.open()
    samples: list[PoseSample] = []
    t0 = time.perf_counter()
    n_frames = int(duration * fps)
    for k in range(n_frames):
        src._k = k
        frame = src.grab(0.0)
        assert isinstance(frame, Frame)
        for s in dev.process(frame):
            if isinstance(s, PoseSample) and s.tool == "probe":
                samples.append(s)
    elapsed = time.perf_counter() - t0
    src.close()
    return PoseTrack.from_samples(samples), dict(dev.counts), n_frames, elapsed


def _true_poses(scene: Scene, poses: PoseTrack) -> PoseTrack:
    """The scene's true poses at the same accepted frames, with negligible covariances."""
    r_t, p_t = scene.pose_at(poses.t_s)
    return PoseTrack.from_arrays(
        poses.t_s,
        matrix_to_quat(r_t),
        p_t,
        poses.valid,
        np.broadcast_to(np.eye(3) * 1e-6, (len(poses), 3, 3)).copy(),
        np.broadcast_to(np.eye(3) * 1e-10, (len(poses), 3, 3)).copy(),
    )


def _crlb(
    scene: Scene, poses: PoseTrack, distances: DistanceTrack, tip: np.ndarray
) -> tuple[float, float, int]:
    """CRLB (RMS, mm) of this acquisition: the valid poses' true tips, each pose's reported covariance, the
    per-pose distance fit's variance; then with perfect poses; and the pairs."""
    pairs, _ = pair_at_poses(poses, distances)
    r_true, p_true = scene.pose_at(poses.t_s[pairs.index])
    tips_true = np.einsum("nij,j->ni", r_true, tip) + p_true
    u, _ = quality.lines_of_sight(scene.seed_mm, tips_true)
    sig = quality.tip_covariance(r_true, tip, quality.CAMERA_SPEC, pairs.cov_p_mm2, pairs.cov_r_rad2)
    var_full = quality.range_variance(u, sig, scene.distance.sigma_mm) + scene.distance.sigma_mm**2 * (
        pairs.d_gain - 1
    )
    var_d = scene.distance.sigma_mm**2 * pairs.d_gain
    crlb = quality.rms_of(np.linalg.inv(quality.fisher_seed(u, var_full)))
    crlb_d = quality.rms_of(np.linalg.inv(quality.fisher_seed(u, var_d)))
    return crlb, crlb_d, len(pairs)


def _tip_error_mm(scene: Scene, poses: PoseTrack, tip: np.ndarray) -> np.ndarray:
    """The poses' own error, for scale (tip error = what the marker pose does to the tip)."""
    valid = poses.valid
    r_all, p_all = scene.pose_at(poses.t_s[valid])
    tip_meas = np.einsum("nij,j->ni", poses.R[valid], tip) + poses.p_mm[valid]
    return np.asarray(np.linalg.norm(tip_meas - (np.einsum("nij,j->ni", r_all, tip) + p_all), axis=1))


def acquisition(seed: int, quick: bool) -> tuple[float, float]:
    base = scenario("S2", seed)
    duration = 40.0 if quick else 120.0
    scene = replace(base, motion=replace(base.motion, max_polar_deg=35.0, duration_s=duration))
    fps = 15.0
    poses, counts, n_frames, elapsed = _camera_poses(scene, duration, fps)
    kd = np.arange(scene.n_distances())
    kd = kd[scene.distance_time(kd) <= duration - 0.5]
    t_d, d = scene.distances(kd)
    distances = DistanceTrack(np.asarray(t_d), np.asarray(d))
    tip = np.asarray(scene.tip_in_marker_mm)
    sol = localize(poses, distances, tip, SolveOptions(spec=quality.CAMERA_SPEC))
    err = float(np.linalg.norm(sol.seed_mm - scene.seed_mm))
    # The same acquisition with the true poses at the same accepted frames: what the camera costs.
    sol_exact = localize(_true_poses(scene, poses), distances, tip, SolveOptions(spec=quality.CAMERA_SPEC))
    err_exact = float(np.linalg.norm(sol_exact.seed_mm - scene.seed_mm))
    crlb, crlb_d, n_pairs = _crlb(scene, poses, distances, tip)
    tip_err = _tip_error_mm(scene, poses, tip)
    valid = poses.valid
    print(
        f"\n### Seed from a camera acquisition (S2 seed {seed}, probe within 35° of vertical, {duration:.0f} s at {fps:.0f} fps)\n"
    )
    print(
        f"- frames {n_frames}, poses accepted {int(valid.sum())} ({100 * valid.mean():.0f} %), pairs {n_pairs}; "
        f"render + pipeline {1e3 * elapsed / n_frames:.1f} ms a frame"
    )
    print(
        f"- refusals: {', '.join(f'{k} {v}' for k, v in sorted(counts.items()) if k != 'frames') or 'none'}"
    )
    print(
        f"- tip error from the marker pose: median {np.median(tip_err):.3f} mm, p95 {np.percentile(tip_err, 95):.3f} mm"
    )
    print(
        f"- seed error {err:.3f} mm; solver r95 {sol.r95_mm:.3f} mm; n_used {sol.n_used}, n_rejected {sol.n_rejected}; "
        f"with the true poses at the same frames {err_exact:.3f} mm"
    )
    print(
        f"- CRLB (RMS) with the reported pose covariances {crlb:.3f} mm; with perfect poses {crlb_d:.3f} mm; "
        f"error / CRLB = {err / crlb:.2f}"
    )
    return err, crlb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20, help="frames per accuracy cell (default 20)")
    ap.add_argument("--jpeg", type=int, default=0, help="JPEG quality of rendered frames (0 = raw)")
    ap.add_argument("--refine", default="edges", choices=[r.value for r in Refine])
    ap.add_argument("--quick", action="store_true", help="fewer cells and a 40 s acquisition")
    ap.add_argument("--runs", type=int, default=3, help="acquisitions (scene seeds 0..runs-1, default 3)")
    ap.add_argument("--far", action="store_true", help="flips also at 1.5 and 2 m (beyond the target range)")
    ap.add_argument("--skip", default="", help="comma list of parts to skip: accuracy,cost,flips,acquisition")
    args = ap.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    refine = Refine(args.refine)
    print(f"OpenCV {cv2.__version__}, {cv2.getNumberOfCPUs()} CPUs")
    if "accuracy" not in skip:
        accuracy(args.frames, args.jpeg, refine, args.quick)
    if "cost" not in skip:
        cost(args.jpeg, refine, args.quick)
    if "flips" not in skip:
        flips(args.quick, args.far)
    if "acquisition" not in skip:
        got = [acquisition(seed, args.quick) for seed in range(args.runs)]
        err = np.array([g[0] for g in got])
        crlb = np.array([g[1] for g in got])
        print(
            f"\nOver {len(got)} acquisitions: RMS seed error {np.sqrt(np.mean(err**2)):.3f} mm, "
            f"RMS CRLB {np.sqrt(np.mean(crlb**2)):.3f} mm, ratio {np.sqrt(np.mean(err**2) / np.mean(crlb**2)):.2f}"
        )


if __name__ == "__main__":
    main()
