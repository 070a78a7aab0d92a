import dataclasses

import numpy as np
import pytest

from seedloc.drivers.scene import Motion, scenario
from seedloc.estimator import quality
from seedloc.estimator.live import LiveConfig, LiveFilter, LiveState
from seedloc.service.livetrace import replay_live
from seedloc.service.offline import acquisition


def _short(name: str, seed: int, seconds: float):
    s = scenario(name, seed)
    return dataclasses.replace(s, motion=dataclasses.replace(s.motion, duration_s=seconds))


def _nees(est, truth):
    v = np.asarray(est.position_mm) - truth
    return float(v @ np.linalg.solve(np.asarray(est.covariance_mm2), v))


@pytest.mark.slow  # six acquisitions through the live filter
def test_live_estimate_is_consistent_over_seeded_runs():
    nees = []
    for seed in range(6):
        scene = _short("S1", seed, 25.0)
        est = replay_live(*acquisition(scene), LiveConfig(tip_mm=scene.tip_in_marker_mm))
        nees.append(_nees(est[-1], scene.seed_mm))
        assert np.linalg.norm(np.asarray(est[-1].position_mm) - scene.seed_mm) < 0.3
    # 6 runs × 3 dof: the mean of a consistent NEES is 3 ± ~1; an overconfident filter gives tens.
    assert 0.8 < np.mean(nees) < 6.0


def test_covariance_symmetric_positive_definite_after_every_update():
    scene = _short("S2", 3, 20.0)
    for e in replay_live(
        *acquisition(scene), LiveConfig(tip_mm=scene.tip_in_marker_mm, spec=quality.CAMERA_SPEC)
    ):
        c = np.asarray(e.covariance_mm2)
        assert np.allclose(c, c.T)
        assert np.linalg.eigvalsh(c)[0] > 0


def test_no_lock_out_when_the_first_readings_are_outliers():
    scene = _short("S1", 1, 30.0)
    poses, dists = acquisition(scene)
    d = dists.d_mm.copy()
    first = np.nonzero(np.isfinite(d))[0][:40]
    d[first] += 25.0  # the first second of readings is garbage
    est = replay_live(poses, dataclasses.replace(dists, d_mm=d), LiveConfig(tip_mm=scene.tip_in_marker_mm))
    assert np.linalg.norm(np.asarray(est[-1].position_mm) - scene.seed_mm) < 0.3
    assert est[-1].n_rejected >= 30


def test_replay_is_deterministic():
    scene = _short("S1", 2, 10.0)
    cfg = LiveConfig(tip_mm=scene.tip_in_marker_mm)
    a = replay_live(*acquisition(scene), cfg)
    b = replay_live(*acquisition(scene), cfg)
    assert [e.as_dict() for e in a] == [e.as_dict() for e in b]


def test_stop_rule_fires_on_a_good_acquisition():
    scene = _short("S1", 4, 20.0)
    est = replay_live(*acquisition(scene), LiveConfig(tip_mm=scene.tip_in_marker_mm))
    ready = [e for e in est if e.stop_ready]
    assert ready, "a 20 s optical hemisphere scan must reach stop-ready"
    assert ready[0].t_s < 12.0
    assert ready[0].state is LiveState.CONVERGED
    assert np.linalg.norm(np.asarray(ready[0].position_mm) - scene.seed_mm) < 1.0


def test_stop_rule_does_not_fire_when_the_probe_moves_along_one_line():
    scene = scenario("updown", 0)
    scene = dataclasses.replace(scene, motion=Motion(protocol="updown", duration_s=20.0, tilt_deg=0.0))
    est = replay_live(*acquisition(scene), LiveConfig(tip_mm=scene.tip_in_marker_mm, time_offset_s=0.06))
    assert est
    assert not any(e.stop_ready for e in est)
    assert est[-1].gdop > 5 or est[-1].coverage < 5


def test_guidance_points_across_the_weak_axis():
    scene = _short("S1", 0, 6.0)
    est = [
        e for e in replay_live(*acquisition(scene), LiveConfig(tip_mm=scene.tip_in_marker_mm)) if e.guidance
    ]
    g = est[-1].guidance
    assert g is not None
    assert np.isclose(np.linalg.norm(g.move_toward), 1.0)
    assert len(g.uncovered_cells) == quality.N_CELLS - est[-1].coverage


def test_bad_samples_are_refused_with_a_reason():
    live = LiveFilter(LiveConfig(tip_mm=(0.0, 0.0, 150.0)))
    live.add_distance(1.0, 10.0)
    with pytest.raises(ValueError, match="earlier"):
        live.add_distance(0.5, 10.0)
    with pytest.raises(ValueError, match=">= 0"):
        live.add_distance(2.0, -1.0)
    with pytest.raises(ValueError, match="tip_mm"):
        LiveConfig(tip_mm=(0.0, float("nan"), 1.0))


def test_tracking_follows_a_step():
    scene = scenario("moving", 1)
    scene = dataclasses.replace(scene, motion=dataclasses.replace(scene.motion, duration_s=75.0))
    est = replay_live(*acquisition(scene), LiveConfig(tip_mm=scene.tip_in_marker_mm, tracking=True))
    after = [e for e in est if e.t_s > 60.0]
    errs = np.array([np.linalg.norm(np.asarray(e.position_mm) - scene.seed_at(e.t_s)) for e in after])
    t = np.array([e.t_s for e in after])
    assert errs[t < 61.0].max() > 2.0  # the step is real...
    assert np.median(errs[(t > 66) & (t < 75)]) < 1.0  # ...and followed


def test_an_always_on_filter_keeps_bounded_buffers_and_stays_right():
    scene = _short("S1", 5, 60.0)
    poses, dists = acquisition(scene)
    live = LiveFilter(LiveConfig(tip_mm=scene.tip_in_marker_mm, max_pairs=600))
    from testkit.replay import add_sample, time_order

    last = None
    sizes = []
    for kind, k in time_order(poses, dists):
        out = add_sample(live, poses, dists, kind, k)
        if out:
            last = out[-1]
        sizes.append(len(live._raw.pose_t))
    assert max(sizes[len(sizes) // 2 :]) < 1200  # 60 s of 60 Hz poses would be 3600
    assert last is not None
    assert np.linalg.norm(np.asarray(last.position_mm) - scene.seed_mm) < 0.2
    assert last.stop_ready
