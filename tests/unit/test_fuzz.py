"""A quick run of the parser fuzzers (testkit/fuzz.py), and a regression test for each bug they found.

The benchmark runs every target with 10^5 random inputs (docs/fuzzing.md); here each target gets a few
hundred, derandomised so the suite is reproducible. Besides "no undocumented exception", every target must
also reach its deep parsers (some inputs parse), which shows the structure-aware mutations get past the
checksums rather than dying at the framing.
"""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import strategies as st

from seedloc.drivers.base import ProtocolError
from seedloc.drivers.ndi import protocol as ndi
from seedloc.service import config as config_mod
from seedloc.service import interchange, pipeline
from seedloc.service.errors import UserError
from testkit import fuzz

QUICK = 200
QUICK_FOR = {"interchange": 500}  # three readers share the inputs; a valid tip file is the rarest

# The deep functions each target must reach with at least one accepted input.
MUST_PARSE = {
    "ndi-text": ["unframe_text", "parse_tx", "parse_phsr", "parse_phinf", "parse_ver", "parse_get"],
    "ndi-binary": ["unframe_binary", "parse_bx", "parse_bx2"],
    "ndi-command": ["decode_command"],
    "probe-codec": ["sp16.decode", "ascii.decode"],
    "probe-reader": ["FrameReader.feed"],
    "interchange": ["poses", "distances", "tip"],
    "config": ["parse_config", "load_config"],
    "command": ["parse_command"],
    "igtl": ["MessageReader.feed", "decode_pose"],
}


@pytest.mark.parametrize("name", sorted(fuzz.TARGETS))
def test_only_documented_errors_come_out(name: str) -> None:
    n = QUICK_FOR.get(name, QUICK)
    r = fuzz.run_target(fuzz.TARGETS[name], n, derandomize=True)
    assert not r.failures, "\n".join(f"{k}: {inp}\n{tb}" for k, (inp, tb) in r.failures.items())
    assert r.inputs >= n
    reached = {fn for (fn, outcome), n in r.outcomes.items() if outcome == "ok" and n}
    assert set(MUST_PARSE[name]) <= reached, (
        f"{name} never got an input through {set(MUST_PARSE[name]) - reached}"
    )
    assert set(r.by_type) - {"ok"}, f"{name} never produced a documented error"


def test_the_harness_reports_an_undocumented_exception_with_its_minimal_input() -> None:
    def check(x: bytes, ctx: fuzz.Ctx) -> None:
        if b"\x07" in x:
            raise IndexError("planted")
        ctx.tally.ok("planted")

    target = fuzz.Target("planted", lambda: st.binary(max_size=20), check, "a parser with a planted bug")
    r = fuzz.run_target(target, 500, derandomize=True)
    assert set(r.failures) == {"IndexError"}
    assert r.failures["IndexError"][0] == repr(b"\x07")  # shrunk to the smallest input


def test_a_time_budget_ends_the_run_early_and_says_so() -> None:
    r = fuzz.run_target(fuzz.TARGETS["ndi-command"], 10**6, derandomize=True, seconds=0.5)
    assert r.stopped_at_budget and not r.failures
    assert 0 < r.inputs < 10**6


def test_the_harness_catches_a_refused_command_that_changes_state() -> None:
    p = copy.deepcopy(fuzz.pipelines()["localizing"])
    before = fuzz.pipeline_snapshot(p)
    p.n_distances += 1
    assert fuzz.pipeline_snapshot(p) != before


def test_the_benchmark_cli_runs_one_target() -> None:
    # As it is run: `python -m benchmarks.fuzz` from the repository root.
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "benchmarks.fuzz",
            "--examples",
            "50",
            "--target",
            "ndi-command",
            "--derandomize",
        ],
        cwd=Path(__file__).resolve().parents[2],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    assert "| ndi-command | " in p.stdout and "| ok |" in p.stdout


# ----- regressions: one per bug the fuzzer found ---------------------------------------------------------
def test_a_config_file_that_is_not_utf8_is_a_config_error(tmp_path: Path) -> None:
    # Found by the config target: load_config(b"\x80") raised UnicodeDecodeError, not ConfigError.
    p = tmp_path / "seedloc.toml"
    p.write_bytes(b"\x80")
    with pytest.raises(config_mod.ConfigError, match=r"seedloc\.toml: cannot read"):
        config_mod.load_config(p)


@pytest.mark.parametrize("payload", [b'{"mode":[]}', b'{"mode":{}}', b'{"mode":["localize"]}'])
def test_a_start_mode_that_is_not_a_string_is_refused(payload: bytes) -> None:
    # Found by the command target: ('start', b'{"mode":[]}') raised TypeError (unhashable list) instead
    # of CommandError, which the daemon's command handler does not catch.
    with pytest.raises(pipeline.CommandError, match="mode must be one of"):
        pipeline.parse_command("start", payload, None, 0)


@pytest.mark.parametrize("url", ["ndi+socket://[", "probe+serial://[::1", "ndi://]x["])
def test_a_device_url_that_does_not_split_is_a_config_error(url: str) -> None:
    # Found by the config target: {'devices': {'tracker': 'ndi+socket://['}} raised urlsplit's
    # ValueError("Invalid IPv6 URL") instead of a ConfigError naming the field.
    role = "probe" if url.startswith("probe") else "tracker"
    with pytest.raises(config_mod.ConfigError, match=rf"devices\.{role} = .* is not a URL"):
        config_mod.parse_config({"devices": {role: url}}, "fuzz.toml")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"tip_mm": [0, 0, 0], "time_offset_s": 1' + "0" * 400 + "}", "time_offset_s must be a number"),
        ('{"tip_mm": [1' + "0" * 400 + ", 0, 0]}", "tip_mm must be a list of 3 finite numbers"),
    ],
)
def test_a_tip_file_with_an_integer_beyond_float_range_is_a_user_error(
    tmp_path: Path, text: str, message: str
) -> None:
    # Found by the interchange target: an integer time_offset_s of 400 digits made math.isfinite raise
    # OverflowError instead of the UserError naming the file.
    p = tmp_path / "tip.json"
    p.write_text(text)
    with pytest.raises(UserError, match=message) as info:
        interchange.read_tip(p)
    assert str(info.value).startswith(str(p))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "[estimator]\nsigma_d_mm = 1" + "0" * 400 + "\n",
            r"estimator\.sigma_d_mm is an integer beyond the float",
        ),
        ("[latency]\nprobe_s = -1" + "0" * 309 + "\n", r"latency\.probe_s is an integer beyond the float"),
        ("[estimator]\ntip_mm = [1" + "0" * 400 + ", 0, 0]\n", r"estimator\.tip_mm must be \[x, y, z\]"),
    ],
)
def test_a_config_integer_beyond_float_range_is_a_config_error(
    tmp_path: Path, text: str, message: str
) -> None:
    # Found by the config target: {'estimator': {'sigma_d_mm': 10**400}} raised OverflowError from float().
    # tomllib reads integers of any size, so the file form below reaches it too.
    p = tmp_path / "seedloc.toml"
    p.write_text(text)
    with pytest.raises(config_mod.ConfigError, match=message):
        config_mod.load_config(p)


@pytest.mark.parametrize("payload", [b"[" * 1100, b'{"mode": ' + b"[" * 2000, b'{"a":' * 800])
def test_a_deeply_nested_command_payload_is_refused(payload: bytes) -> None:
    # Found by the command target: ('start', b'[' * 981) made json.loads raise RecursionError, which the
    # daemon's command handler does not catch; a payload under the 4 kB limit can nest 4000 deep.
    with pytest.raises(pipeline.CommandError, match="not JSON"):
        pipeline.parse_command("start", payload, None, 0)


@pytest.mark.parametrize("value", ["[" * 1100 + "1" + "]" * 1100, "{a = " * 1100 + "1" + "}" * 1100])
def test_a_config_value_nested_too_deeply_is_a_config_error(tmp_path: Path, value: str) -> None:
    # Found by the config target: 'node = [[[...1]]]' 1100 deep made tomllib raise RecursionError.
    p = tmp_path / "seedloc.toml"
    p.write_text(f"node = {value}\n")
    with pytest.raises(config_mod.ConfigError, match="nested too deeply"):
        config_mod.load_config(p)


def test_a_config_integer_beyond_the_digit_limit_is_a_config_error(tmp_path: Path) -> None:
    # Found by the config target at 10^5 inputs: '"eevices" = 1010…' (6000 digits) made tomllib raise
    # ValueError (Python's 4300-digit limit for int()).
    p = tmp_path / "seedloc.toml"
    p.write_text('"eevices" = ' + "10" * 3000 + "\n")
    with pytest.raises(config_mod.ConfigError, match="not a usable TOML value"):
        config_mod.load_config(p)


@pytest.mark.parametrize("payload", ["G." + "0" * 6003 + ".000", "G.003." + "1" * 5000, "G.\u00b2.001"])
def test_an_apirev_reply_with_an_unconvertible_number_is_a_protocol_error(payload: str) -> None:
    # Found by the ndi-text target: b'G.' + b'0' * 6003 + b'.000' + CRC + CR made int() raise ValueError
    # (Python's 4300-digit limit) instead of ProtocolError.
    with pytest.raises(ProtocolError, match="bad APIREV reply"):
        ndi.parse_apirev(ndi.unframe_text(ndi.frame_text(payload.encode())) if payload.isascii() else payload)


def test_a_tip_file_nested_too_deeply_is_a_user_error(tmp_path: Path) -> None:
    # Not hit by the interchange target in its budget, but the same json.loads RecursionError the
    # command target found in parse_command: confirmed by hand with a file of 1100 '['.
    p = tmp_path / "tip.json"
    p.write_text("[" * 1100)
    with pytest.raises(UserError, match="nested too deeply") as info:
        interchange.read_tip(p)
    assert str(info.value).startswith(str(p))
