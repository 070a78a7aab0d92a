"""Fuzzing of every parser that takes outside input: only the documented errors may come out.

    .venv/bin/python -m benchmarks.fuzz --examples 100000 [--target NAME ...]

Targets (`--list` prints them with what they check):

- ndi-text      NDI text replies: reply_size, unframe_text and every text parser (TX, PHSR, PHRQ, PHINF,
                VER, APIREV, GET, generic/ERRORxx) on random bytes and on mutated build_* replies that are
                re-framed with a correct CRC, so the mutation reaches the parser. Allowed: ProtocolError,
                DeviceReplyError.
- ndi-binary    NDI binary replies: reply_size, unframe_binary, parse_bx, parse_bx2 on random bytes, text
                frames and mutated build_bx / build_bx2 bodies re-framed with correct CRCs. Same errors.
- ndi-command   the emulator's decode_command on random and mutated command lines. Allowed: CommandError.
- probe-codec   each probe codec's decode (mutated frames re-checksummed) and scan (its offsets must stay
                inside the buffer). Allowed: FrameError / ProtocolError.
- probe-reader  FrameReader fed valid frames, garbage, valid frames, in random chunks: nothing escapes, the
                frames before the garbage all come out, and the reader resynchronises (every valid frame
                after the first one past the garbage comes out, in order).
- interchange   read_poses / read_distances / read_tip on arbitrary bytes and mutated valid files.
                Allowed: UserError, whose message starts with the file's path.
- config        parse_config on TOML-like dicts (random and mutated valid ones) and load_config on
                arbitrary or mutated TOML text. Allowed: ConfigError.
- igtl          OpenIGTLink streams (pyigtl-packed TRANSFORM/POSITION/STRING/POINT, header v1/v2 with
                metadata, mutated with and without a corrected CRC, noise) fed to MessageReader in random
                chunks, then decode_pose. Allowed: ProtocolError; intact leading messages all come out and
                a pose marked valid is finite.
- command       parse_command then Pipeline.on_command on pipelines in each state (fed real samples).
                Allowed: CommandError, and a refused command leaves the pipeline's observable state as it
                was (status, state, latest estimate, calibration, live filter and its pair count).

Each target runs under hypothesis with `settings(max_examples=N, deadline=None, database=None,
derandomize=False)`. Prints per target: inputs run (including hypothesis's shrinking), wall time,
inputs/s, outcomes by exception type; exits 1 on any undocumented exception or broken property, after
printing the minimal failing input. Progress goes to stderr. The targets and their runner are in
testkit/fuzz.py; tests/unit/test_fuzz.py runs the same properties with a few hundred inputs each.
"""

from __future__ import annotations

import argparse
import sys

from testkit.fuzz import TARGETS, Result, run_target


def _print_result(r: Result, verbose: bool) -> None:
    rate = r.inputs / r.seconds if r.seconds > 0 else float("nan")
    types = ", ".join(f"{k} {v}" for k, v in sorted(r.by_type.items(), key=lambda kv: -kv[1]))
    verdict = "FAIL" if r.failures else ("ok (time budget)" if r.stopped_at_budget else "ok")
    print(
        f"| {r.target} | {r.inputs} | {r.seconds:.1f} s | {rate:.0f}/s | {types} | {len(r.failures)} | {verdict} |"
    )
    if verbose:
        for (fn, outcome), n in sorted(r.outcomes.items()):
            print(f"    {fn}: {outcome} {n}")
    for kind, (inp, tb) in r.failures.items():
        print(f"\n{r.target}: undocumented {kind}; minimal input:\n  {inp}\n{tb}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.fuzz",
        description="Fuzz every parser of outside input with hypothesis; fail on any undocumented exception.",
        epilog="Targets: " + "; ".join(f"{t.name} ({t.summary})" for t in TARGETS.values()),
    )
    ap.add_argument(
        "--examples", type=int, default=100_000, help="hypothesis max_examples per target (100000)"
    )
    ap.add_argument(
        "--target", action="append", choices=sorted(TARGETS), help="run only this target (repeatable)"
    )
    ap.add_argument(
        "--seconds", type=float, help="time budget per target: stop generating after this (default: none)"
    )
    ap.add_argument("--derandomize", action="store_true", help="fixed seed (default: a fresh random run)")
    ap.add_argument("--verbose", action="store_true", help="outcomes per parser function, not only per type")
    ap.add_argument("--list", action="store_true", help="list the targets and exit")
    args = ap.parse_args(argv)
    if args.list:
        for t in TARGETS.values():
            print(f"{t.name:14} {t.summary}")
        return 0
    names = args.target or list(TARGETS)
    print("| target | inputs | time | inputs/s | outcomes by type | undocumented | verdict |")
    print("|---|---|---|---|---|---|---|")
    failed = False
    for name in names:
        print(f"fuzzing {name} with {args.examples} examples...", file=sys.stderr, flush=True)
        r = run_target(
            TARGETS[name], args.examples, derandomize=args.derandomize, progress=True, seconds=args.seconds
        )
        _print_result(r, args.verbose)
        sys.stdout.flush()
        failed |= bool(r.failures)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
