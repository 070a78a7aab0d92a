"""Tool navigation benchmark (issue 14): a navigated pointer's distance to the seed against the truth.

    .venv/bin/python -m benchmarks.navigation --seconds 30 --runs 5

Scene S1 (optical tracker, 60 Hz) with the scene's pointer, fed in time order through the Pipeline (the
probe localises the seed) and the Navigator (every pointer pose against the latest estimate), as the
daemon does. Once the estimate is stop-ready, each tool message is compared with the truth at its pose
time: the target is |distance − true distance| ≤ 0.1 mm + the seed's own error |ŝ − s|, for every pose.
Also: the pointer's own tip noise along the line to the seed (the emulated tracker's pose noise at a
120 mm lever, which the target leaves no room for), the normalised error's spread (distance_sd_mm's
consistency; it includes the configured tip_sd_mm, a calibration error the emulated pointer does not
have) and the navigator's time per pose.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from seedloc.drivers.scene import scenario
from seedloc.service.navigation import Navigator
from seedloc.service.pipeline import Calibration, Pipeline
from testkit.navigation import pointer_config, pointer_poses


def run(rng_seed: int, seconds: float) -> dict[str, float]:
    scene = scenario("S1", rng_seed)
    cfg = pointer_config(scene, "bench")
    p = Pipeline(cfg, Calibration(scene.tip_in_marker_mm, 0.0, "bench"), 0.0, None)
    nav = Navigator(cfg, 0.0)
    excess, z, tip_along = [], [], []
    nav_s = 0.0
    n_nav = 0
    for k, s in pointer_poses(scene, seconds, p):
        t0 = time.perf_counter()
        outs = nav.on_pose(s, p.latest)
        nav_s += time.perf_counter() - t0
        n_nav += 1
        est = p.latest
        if not outs or est is None or not est["stop_ready"]:
            continue
        m = outs[0].payload
        t = float(scene.pose_time(k))
        true_d = float(np.linalg.norm(scene.seed_at(t) - scene.pointer_tip_at(t)))
        seed_err = float(np.linalg.norm(np.asarray(est["position_mm"]) - scene.seed_at(t)))
        tip_along.append(
            float((np.asarray(m["tip_mm"]) - scene.pointer_tip_at(t)) @ np.asarray(m["direction"]))
        )
        excess.append(abs(m["distance_mm"] - true_d) - seed_err)
        z.append((m["distance_mm"] - true_d) / m["distance_sd_mm"])
    ex = np.asarray(excess)
    return {
        "rng_seed": rng_seed,
        "compared": len(ex),
        "within_target": float(np.mean(ex <= 0.1)),
        "tip_noise_along_rms_mm": float(np.sqrt(np.mean(np.square(tip_along)))),
        "excess_p50_mm": float(np.percentile(ex, 50)),
        "excess_p99_mm": float(np.percentile(ex, 99)),
        "excess_max_mm": float(ex.max()),
        "z_sd": float(np.std(z)),
        "us_per_pose": 1e6 * nav_s / n_nav,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args(argv)
    results = [run(seed, args.seconds) for seed in range(args.runs)]
    print(
        "| run | poses compared | within 0.1 mm + seed error | excess p50 / p99 / max | the pointer's own tip noise "
        "along the line, RMS | normalised error sd | navigator per pose |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in results:
        print(
            f"| {r['rng_seed']} | {r['compared']} | {100 * r['within_target']:.1f} % | {r['excess_p50_mm']:.3f} / "
            f"{r['excess_p99_mm']:.3f} / {r['excess_max_mm']:.3f} mm | {r['tip_noise_along_rms_mm']:.3f} mm | {r['z_sd']:.2f} | {r['us_per_pose']:.0f} µs |"
        )
    print(json.dumps(results))
    return 0 if all(r["within_target"] == 1.0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
