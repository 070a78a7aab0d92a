"""The re-anchor off the sample path: solved on another thread, adopted at a point the data fix."""

import dataclasses
import threading
from concurrent.futures import Executor, Future, ThreadPoolExecutor

import numpy as np

from seedloc.drivers.scene import scenario
from seedloc.estimator import anchor
from seedloc.estimator.live import LiveConfig, LiveFilter
from seedloc.service.livetrace import replay_live
from seedloc.service.offline import acquisition


def _short(name: str, seed: int, seconds: float):
    s = scenario(name, seed)
    return dataclasses.replace(s, motion=dataclasses.replace(s.motion, duration_s=seconds))


class _Held(Executor):
    """Solves nothing until released: the filter must go on without the anchor it asked for."""

    def __init__(self) -> None:
        self.pending: list[tuple[Future, anchor.AnchorInput]] = []

    def submit(self, fn, /, *args, **kwargs):  # type: ignore[no-untyped-def]
        f: Future = Future()
        self.pending.append((f, args[0]))
        return f

    def release(self) -> None:
        for f, inp in self.pending:
            f.set_result(anchor.solve_anchor(inp))
        self.pending.clear()


def _samples(scene):
    poses, dists = acquisition(scene)
    i = j = 0
    while i < len(poses) or j < len(dists):
        if j >= len(dists) or (i < len(poses) and poses.t_s[i] <= dists.t_s[j]):
            yield "pose", (float(poses.t_s[i]), poses.q_wxyz[i], poses.p_mm[i], bool(poses.valid[i]))
            i += 1
        else:
            d = float(dists.d_mm[j])
            yield "distance", (float(dists.t_s[j]), None if not np.isfinite(d) else d)
            j += 1


def test_anchors_solved_on_a_worker_thread_give_the_same_estimates():
    scene = _short("S2", 1, 15.0)  # camera grade: noise learned, τ stepped and every reading re-paired
    cfg = LiveConfig(tip_mm=scene.tip_in_marker_mm)
    threads: set[str] = set()

    def solve_noting_thread(inp: anchor.AnchorInput) -> anchor.AnchorResult:
        threads.add(threading.current_thread().name)
        return anchor.solve_anchor(inp)

    class Noting(ThreadPoolExecutor):
        def submit(self, fn, /, *args, **kwargs):  # type: ignore[no-untyped-def]
            return super().submit(solve_noting_thread, *args, **kwargs)

    inline = replay_live(*acquisition(scene), cfg)
    with Noting(max_workers=1, thread_name_prefix="test-anchor") as worker:
        threaded = replay_live(*acquisition(scene), cfg, worker)
    assert threads and all(t.startswith("test-anchor") for t in threads)
    assert sum(e.anchored for e in inline) > 20
    assert [e.as_dict() for e in threaded] == [e.as_dict() for e in inline]


def test_samples_are_filtered_and_published_while_an_anchor_is_being_solved():
    scene = _short("S1", 2, 8.0)
    held = _Held()
    live = LiveFilter(LiveConfig(tip_mm=scene.tip_in_marker_mm), held)
    reference = LiveFilter(LiveConfig(tip_mm=scene.tip_in_marker_mm))
    published_while_held = 0
    for kind, args in _samples(scene):
        held_before = bool(held.pending)
        out = (live.add_pose if kind == "pose" else live.add_distance)(*args)
        ref = (reference.add_pose if kind == "pose" else reference.add_distance)(*args)
        if held_before and out:
            published_while_held += len(out)
            assert not any(e.anchored for e in out)  # nothing adopted until the solve is back
        # Released half-way to the next anchor point (where the filter would wait for it): every
        # estimate made meanwhile, and every one after, is the inline filter's.
        if held.pending and live._since_anchor == live.cfg.reanchor_every // 2:
            held.release()
        assert [e.as_dict() for e in out] == [e.as_dict() for e in ref]
    assert published_while_held > 100
    assert reference.estimate is not None and reference.estimate.stop_ready


def test_an_anchor_costs_a_bounded_number_of_pair_evaluations_per_reading():
    """The batch grows with the session; anchors thin out with it, so the work per reading stays bounded
    (every 2 % of the batch: about 50 pair evaluations per reading), where a fixed period grows without
    bound (n/10 per reading after n pairs)."""
    scene = _short("S1", 4, 50.0)

    def evaluations_per_pair(fraction: float) -> tuple[float, int]:
        sizes: list[int] = []

        class Counting(Executor):
            def submit(self, fn, /, *args, **kwargs):  # type: ignore[no-untyped-def]
                sizes.append(len(args[0].pairs))
                f: Future = Future()
                f.set_result(fn(*args))
                return f

        est = replay_live(
            *acquisition(scene),
            LiveConfig(tip_mm=scene.tip_in_marker_mm, reanchor_fraction=fraction),
            Counting(),
        )
        assert np.linalg.norm(np.asarray(est[-1].position_mm) - scene.seed_mm) < 0.2
        return sum(sizes) / est[-1].n_pairs, est[-1].n_pairs

    bounded, n = evaluations_per_pair(0.02)
    fixed, _ = evaluations_per_pair(0.0)
    assert n > 2000
    assert bounded < 60
    assert fixed > n / 25  # Σ n/10 over the session: N/20 per reading
