"""The offline verbs end to end through main(), including every kind of bad input."""

import json
from pathlib import Path

import numpy as np
import pytest

from seedloc.estimator.sync import DistanceTrack, PoseTrack
from seedloc.service import interchange
from seedloc.service.calibration_detail import load_detail
from seedloc.service.cli import main


@pytest.fixture(scope="module")
def s1(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("s1")
    assert main(["simulate", "S1", str(out), "--seed", "4"]) == 0
    return out


def _solve(folder: Path, *extra: str) -> list[str]:
    return [
        "solve",
        "--poses",
        str(folder / "poses.csv"),
        "--distances",
        str(folder / "distances.csv"),
        *extra,
    ]


def test_simulate_then_solve_finds_the_truth(s1, capsys):
    capsys.readouterr()
    assert main(_solve(s1, "--tip-mm", "5,-8,150", "--time-offset", "0", "--baseline")) == 0
    out = json.loads(capsys.readouterr().out)
    truth = json.loads((s1 / "truth.json").read_text())
    assert np.linalg.norm(np.subtract(out["seed_mm"], truth["seed_mm"])) < 0.2
    for key in ("covariance_mm2", "r95_mm", "time_offset_s", "residual_rms_mm", "n_used", "n_rejected"):
        assert key in out
    assert "seed_mm" in out["baseline"]


def test_calibrate_tip_output_is_accepted_as_tip(tmp_path, capsys):
    assert main(["simulate", "S3", str(tmp_path), "--seed", "1"]) == 0
    tip_file = tmp_path / "tip.json"
    assert (
        main(
            [
                "calibrate-tip",
                "--poses",
                str(tmp_path / "poses.csv"),
                "--distances",
                str(tmp_path / "distances.csv"),
                "--time-offset",
                "0",
                "--out",
                str(tip_file),
            ]
        )
        == 0
    )
    cal = json.loads(tip_file.read_text())
    assert np.linalg.norm(np.subtract(cal["tip_mm"], [5, -8, 150])) < 0.5
    # Its plots beside it, for the cart's calibration page once a daemon loads this tip file.
    detail = load_detail(tip_file, tuple(cal["tip_mm"]), cal["time_offset_s"])
    assert detail is not None and detail["tau_profile"]["tau_s"] == []  # τ was given: no profile
    assert detail["residuals"]["n"] == cal["n_used"] + cal["n_rejected"]
    capsys.readouterr()
    assert main(_solve(tmp_path, "--tip", str(tip_file), "--time-offset", "0")) == 0
    assert "seed_mm" in json.loads(capsys.readouterr().out)


def test_the_tip_file_s_covariance_is_counted_and_checked(s1, tmp_path, capsys):
    """Localising from one side (S1), the seed moves with the tip's axial error: with the tip file's
    covariance the tip is refined from it (reported, with its covariance after the readings) and the seed's
    covariance widens; the same tip typed in is taken as exact. A malformed covariance is refused."""
    cal = {
        "tip_mm": [5.0, -8.0, 150.0],
        "tip_covariance_mm2": [[0.0015, 0, 0], [0, 0.0013, 0], [0, 0, 0.0004]],
    }
    tip_file = tmp_path / "tip.json"
    tip_file.write_text(json.dumps(cal))
    capsys.readouterr()
    assert main(_solve(s1, "--tip", str(tip_file), "--time-offset", "0")) == 0
    with_file = json.loads(capsys.readouterr().out)
    assert main(_solve(s1, "--tip-mm", "5,-8,150", "--time-offset", "0")) == 0
    exact = json.loads(capsys.readouterr().out)
    assert np.linalg.norm(np.subtract(with_file["seed_mm"], exact["seed_mm"])) < exact["r95_mm"]
    assert with_file["r95_mm"] > 1.1 * exact["r95_mm"]
    assert "tip_mm" not in exact
    assert np.linalg.norm(np.subtract(with_file["tip_mm"], cal["tip_mm"])) < 0.2
    assert np.trace(with_file["tip_covariance_mm2"]) < np.trace(cal["tip_covariance_mm2"])
    cal["tip_covariance_mm2"] = [[1.0, 0.0], [0.0, 1.0]]
    tip_file.write_text(json.dumps(cal))
    assert main(_solve(s1, "--tip", str(tip_file), "--time-offset", "0")) == 2
    assert "tip_covariance_mm2: tip covariance must be a 3×3 matrix" in capsys.readouterr().err


def test_a_range_offset_the_data_cannot_show_is_counted_by_its_budget(s1, tmp_path, capsys):
    """A constant 0.4-mm offset of every distance moves the seed out of its ellipsoid. With
    --range-offset-sd 0.4 (the budget a bench test would give) the offset is carried along the tip's axis,
    where the readings of a tilting probe tell it from a seed shift (reference/estimation.md: a fitted tip
    absorbs a range bias): the seed comes back, inside its ellipsoid. A budget that is no sd is refused,
    naming the option."""
    poses, dists = interchange.read_poses(s1 / "poses.csv"), interchange.read_distances(s1 / "distances.csv")
    p, d = poses.t_s < poses.t_s[0] + 30.0, dists.t_s < poses.t_s[0] + 30.0  # enough, and quicker
    interchange.write_poses(
        tmp_path / "poses.csv", PoseTrack(poses.t_s[p], poses.q_wxyz[p], poses.p_mm[p], poses.valid[p])
    )
    interchange.write_distances(tmp_path / "distances.csv", DistanceTrack(dists.t_s[d], dists.d_mm[d] + 0.4))
    truth = np.asarray(json.loads((s1 / "truth.json").read_text())["seed_mm"])

    def m2(out: dict) -> float:
        err = np.subtract(out["seed_mm"], truth)
        return float(err @ np.linalg.solve(out["covariance_mm2"], err))

    capsys.readouterr()
    assert main(_solve(tmp_path, "--tip-mm", "5,-8,150", "--time-offset", "0")) == 0
    without = json.loads(capsys.readouterr().out)
    assert (
        main(_solve(tmp_path, "--tip-mm", "5,-8,150", "--time-offset", "0", "--range-offset-sd", "0.4")) == 0
    )
    budget = json.loads(capsys.readouterr().out)
    assert without["range_offset_sd_mm"] == 0.0 and budget["range_offset_sd_mm"] == 0.4
    assert m2(without) > 20.0  # confidently wrong
    assert m2(budget) < 7.81  # inside the 95 % ellipsoid
    assert np.linalg.norm(np.subtract(budget["seed_mm"], truth)) < 0.3 * np.linalg.norm(
        np.subtract(without["seed_mm"], truth)
    )
    assert main(_solve(s1, "--tip-mm", "5,-8,150", "--range-offset-sd", "-1")) == 2
    assert (
        "--range-offset-sd: the range offset's sd must be a finite number of mm >= 0"
        in capsys.readouterr().err
    )


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


GOOD_POSES = "t_s,qw,qx,qy,qz,x_mm,y_mm,z_mm\n0.0,1,0,0,0,0,0,0\n0.1,1,0,0,0,1,0,0\n"
GOOD_DIST = "t_s,d_mm\n0.05,10\n"


@pytest.mark.parametrize(
    ("poses", "dists", "message"),
    [
        ("t_s,qw,qx,qy,qz,x_mm,y_mm\n0,1,0,0,0,0,0\n", GOOD_DIST, "poses.csv:1: missing column(s) z_mm"),
        (
            "t_s,qw,qx,qy,qz,x_mm,y_mm,z_mm\n0,1,0,0,0,abc,0,0\n",
            GOOD_DIST,
            "poses.csv:2: x_mm is not a number: 'abc'",
        ),
        ("t_s,qw,qx,qy,qz,x_mm,y_mm,z_mm\n0,1,0,0,0,nan,0,0\n", GOOD_DIST, "poses.csv:2: x_mm is nan"),
        (GOOD_POSES, "t_s,d_mm\n0.05,-1\n", "distances.csv:2: d_mm is negative"),
        ("t_s,qw,qx,qy,qz,x_mm,y_mm,z_mm\n0,0,0,0,0,0,0,0\n", GOOD_DIST, "poses.csv:2: zero quaternion"),
        ("", GOOD_DIST, "poses.csv: empty file"),
        ("t_s,qw,qx,qy,qz,x_mm,y_mm,z_mm\n", GOOD_DIST, "poses.csv: no data rows"),
        (GOOD_POSES, "t_s,d_mm\n0.05,10\n0.01,11\n", "distances.csv:3: t_s 0.01 is earlier"),
        (GOOD_POSES, "t_s,d_mm\n0.05,10,3\n", "distances.csv:2: 3 fields, the header has 2"),
        (GOOD_POSES, GOOD_DIST, "only 1 usable distance–pose pairs"),
    ],
)
def test_bad_input_is_one_line_naming_file_and_line(tmp_path, capsys, poses, dists, message):
    _write(tmp_path / "poses.csv", poses)
    _write(tmp_path / "distances.csv", dists)
    code = main(_solve(tmp_path, "--tip-mm", "0,0,150", "--time-offset", "0"))
    err = capsys.readouterr().err
    assert code == 2
    assert message in err
    assert len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_missing_file_and_bad_tip_option(tmp_path, capsys):
    assert (
        main(["solve", "--poses", str(tmp_path / "nope.csv"), "--distances", "x", "--tip-mm", "0,0,1"]) == 2
    )
    assert "no such file" in capsys.readouterr().err
    _write(tmp_path / "poses.csv", GOOD_POSES)
    _write(tmp_path / "distances.csv", GOOD_DIST)
    assert main(_solve(tmp_path, "--tip-mm", "1,2")) == 2
    assert "--tip-mm must be three" in capsys.readouterr().err


def _first_seconds(folder: Path, out: Path, seconds: float) -> Path:
    """The acquisition in folder cut after `seconds` (both files start with t_s), with its truth."""
    out.mkdir()
    for name in ("poses.csv", "distances.csv"):
        head, *rows = (folder / name).read_text().splitlines()
        kept = [r for r in rows if float(r.split(",", 1)[0]) <= seconds]
        assert 0 < len(kept) < len(rows)
        _write(out / name, "\n".join([head, *kept]) + "\n")
    (out / "truth.json").write_text((folder / "truth.json").read_text())
    return out


@pytest.mark.slow  # two replays through the live filter
def test_solve_live_writes_a_trace_and_is_deterministic(s1, tmp_path, capsys):
    # The first 30 s of the 120 s: stop-ready comes within 5 s, and the live filter's cost grows faster
    # than the acquisition's length (the whole of it takes minutes for the two runs).
    s1 = _first_seconds(s1, tmp_path / "s1-30s", 30.0)
    traces = []
    for i in range(2):
        trace = tmp_path / f"trace{i}.csv"
        capsys.readouterr()
        assert (
            main(_solve(s1, "--tip-mm", "5,-8,150", "--time-offset", "0", "--live", "--trace", str(trace)))
            == 0
        )
        out = json.loads(capsys.readouterr().out)
        assert out["live"]["stop_ready"] is True
        traces.append(trace.read_text())
    lines = traces[0].splitlines()
    assert lines[0] == "t_s,x_mm,y_mm,z_mm,r95_mm,state"
    assert len(lines) > 1000
    assert traces[0] == traces[1]
    truth = json.loads((s1 / "truth.json").read_text())
    x, y, z = (float(v) for v in lines[-1].split(",")[1:4])
    assert np.linalg.norm(np.subtract([x, y, z], truth["seed_mm"])) < 0.2


def test_trace_without_live_is_refused(s1, capsys):
    assert main(_solve(s1, "--tip-mm", "5,-8,150", "--trace", "x.csv")) == 2
    assert "--trace needs --live" in capsys.readouterr().err


def test_invalid_rows_may_leave_the_pose_blank(tmp_path):
    """A tracker export writes a missing tool as valid = 0 with no pose; a valid row must be complete."""
    from seedloc.service.errors import UserError
    from seedloc.service.interchange import read_poses

    p = _write(
        tmp_path / "poses.csv",
        "t_s,qw,qx,qy,qz,x_mm,y_mm,z_mm,valid\n0.0,1,0,0,0,0,0,0,1\n0.1,,,,,,,,0\n0.2,1,0,0,0,2,0,0,1\n",
    )
    poses = read_poses(p)
    assert poses.valid.tolist() == [True, False, True]
    assert np.all(np.isfinite(poses.p_mm)) and np.all(np.isfinite(poses.q_wxyz))
    _write(p, "t_s,qw,qx,qy,qz,x_mm,y_mm,z_mm,valid\n0.0,1,0,0,0,0,0,0,1\n0.1,,,,,,,,1\n")
    with pytest.raises(UserError, match=r"poses.csv:3: qw is not a number: ''"):
        read_poses(p)
    _write(p, "t_s,qw,qx,qy,qz,x_mm,y_mm,z_mm,valid\n0.0,1,0,0,0,0,0,0,1\n0.1,1,0,0,0,,,,0\n")
    with pytest.raises(UserError, match=r"poses.csv:3: x_mm is not a number: ''"):
        read_poses(p)  # a half-blank row is a damaged row, not a missing tool


def test_a_verb_imports_only_its_own_module() -> None:
    """`seedloc run` lives for months: it must not carry the page server (aiohttp) or the camera
    calibration (OpenCV) that other verbs need, while `seedloc --help` still lists every verb; and
    `seedloc solve` starts without any of them."""
    import subprocess
    import sys

    from testkit.processes import PY

    probe = (
        "import sys; from seedloc.service import cli; p = cli._build_parser({verb}); "
        "print(sorted(m for m in ('cv2', 'aiohttp') if m in sys.modules))"
    )
    only_run = subprocess.run(
        [sys.executable, "-c", probe.format(verb="'run'")], capture_output=True, text=True, check=True
    )
    assert only_run.stdout.strip() == "[]", only_run.stdout
    everything = subprocess.run(
        [sys.executable, "-c", probe.format(verb="None")], capture_output=True, text=True, check=True
    )
    assert everything.stdout.strip() == "['aiohttp', 'cv2']", everything.stdout
    listed = subprocess.run([*PY, "--help"], capture_output=True, text=True, check=True)
    assert all(verb in listed.stdout for verb in ("run", "demo", "ui", "camera-calibrate", "replay"))
    # A verb outside VERBS (`solve`) imports none of their modules: it used to import them all.
    solve_help = (
        "import contextlib, io, sys; from seedloc.service import cli\n"
        "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
        "    cli.main(['solve', '--help'])\n"
        "print(sorted(m for m in ('cv2', 'aiohttp', 'seedloc.service.navigation') if m in sys.modules))"
    )
    only_solve = subprocess.run(
        [sys.executable, "-c", solve_help], capture_output=True, text=True, check=True
    )
    assert only_solve.stdout.strip() == "[]", only_solve.stdout
