"""The re-anchor off the sample path: solved on another thread, adopted at the first anchor point after
it is solved, never waited for; a replay given those points reproduces every estimate."""

import dataclasses
import threading
from concurrent.futures import Executor, Future, ThreadPoolExecutor, wait

import numpy as np

from seedloc.drivers.scene import scenario
from seedloc.estimator import anchor
from seedloc.estimator.live import LiveConfig, LiveFilter
from seedloc.service.livetrace import feed, replay_live
from seedloc.service.offline import acquisition


def _short(name: str, seed: int, seconds: float):
    s = scenario(name, seed)
    return dataclasses.replace(s, motion=dataclasses.replace(s.motion, duration_s=seconds))


class _NoWait(Future):
    """A future the filter may take the result of only once it is done: waiting for it would block the
    pipeline thread behind the batch."""

    def result(self, timeout=None):  # type: ignore[no-untyped-def]
        assert self.done(), "the filter waited for an anchor still being solved"
        return super().result(timeout)


class _Held(Executor):
    """Solves nothing until released: the filter must go on without the anchor it asked for."""

    def __init__(self) -> None:
        self.pending: list[tuple[Future, anchor.AnchorInput]] = []

    def submit(self, fn, /, *args, **kwargs):  # type: ignore[no-untyped-def]
        f: Future = _NoWait()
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


def _run(live: LiveFilter, scene, release=None) -> list:
    out = []
    for kind, args in _samples(scene):
        out += (live.add_pose if kind == "pose" else live.add_distance)(*args)
        if release is not None:
            release(live)
    return out


def test_anchors_solved_on_a_worker_thread_replay_the_same_given_where_they_were_adopted():
    scene = _short("S2", 1, 15.0)  # camera grade: noise learned, τ stepped and every reading re-paired
    cfg = LiveConfig(tip_mm=scene.tip_in_marker_mm)
    threads: set[str] = set()

    def solve_noting_thread(inp: anchor.AnchorInput) -> anchor.AnchorResult:
        threads.add(threading.current_thread().name)
        return anchor.solve_anchor(inp)

    submitted: list[Future] = []

    class Noting(ThreadPoolExecutor):
        def submit(self, fn, /, *args, **kwargs):  # type: ignore[no-untyped-def]
            f = super().submit(solve_noting_thread, *args, **kwargs)
            submitted.append(f)
            return f

    def at_the_pace_of_samples(_: LiveFilter) -> None:
        # The samples come as fast as the loop can feed them, and a busy box would leave the worker with
        # no anchor solved before the replay ends (2 adopted of 3 wanted, once in make test). Between two
        # samples the feeder, not the filter, lets the worker catch up, as real-time samples do.
        wait(submitted)

    with Noting(max_workers=1, thread_name_prefix="test-anchor") as worker:
        threaded = _run(LiveFilter(cfg, worker), scene, at_the_pace_of_samples)
    assert threads and all(t.startswith("test-anchor") for t in threads)
    adopted = frozenset(i for i, e in enumerate(threaded) if e.anchored)
    assert len(adopted) >= 3
    replayed = feed(LiveFilter(cfg, None, adopted), *acquisition(scene))
    assert [e.as_dict() for e in replayed] == [e.as_dict() for e in threaded]
    assert [e.anchored for e in replayed] == [e.anchored for e in threaded]


def test_an_anchor_solved_late_is_adopted_later_without_the_filter_ever_waiting():
    scene = _short("S1", 2, 8.0)
    cfg = LiveConfig(tip_mm=scene.tip_in_marker_mm)
    held = _Held()

    def release_three_anchor_points_late(live: LiveFilter) -> None:
        if held.pending and live._since_anchor >= 3 * live.cfg.reanchor_every:
            held.release()

    late = _run(LiveFilter(cfg, held), scene, release_three_anchor_points_late)
    inline = _run(LiveFilter(cfg), scene)
    adopted = frozenset(i for i, e in enumerate(late) if e.anchored)
    inline_adopted = [i for i, e in enumerate(inline) if e.anchored]
    # Every adoption came later than the inline filter's (which adopts at the next anchor point), and
    # the estimates meanwhile were published from the anchor before.
    assert len(adopted) > 5 and min(adopted) > inline_adopted[0]
    assert np.diff(sorted(adopted)).min() >= 2 * cfg.reanchor_every
    assert late[-1].stop_ready and np.linalg.norm(np.asarray(late[-1].position_mm) - scene.seed_mm) < 0.3
    # Given the points where it adopted, the inline filter makes the same estimates, bit for bit.
    replayed = _run(LiveFilter(cfg, None, adopted), scene)
    assert [e.as_dict() for e in replayed] == [e.as_dict() for e in late]
    assert [e.anchored for e in replayed] == [e.anchored for e in late]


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
