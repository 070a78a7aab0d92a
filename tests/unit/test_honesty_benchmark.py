"""The honesty benchmark's own bookkeeping (benchmarks/honesty.py): the paired comparison with the plain solver,
the tables re-printed from a saved run, and two saved runs paired."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks import honesty
from testkit.acquisition import generate


@pytest.fixture(scope="module")
def results() -> list[dict[str, object]]:
    runs = [generate("optical", np.random.default_rng(seed), 20.0) for seed in (3, 4, 5)]
    return [honesty.evaluate(run, live=False) | {"index": i} for i, run in enumerate(runs)]


def test_the_summary_pairs_seedlocs_error_with_the_plain_solvers_run_by_run(
    results: list[dict[str, object]],
) -> None:
    s = honesty.summarise(results)["optical"]
    d2 = np.array([float(r["err_mm"]) ** 2 - float(r["plain_err_mm"]) ** 2 for r in results])  # type: ignore[arg-type]
    assert s["paired_d2_mm2"] == pytest.approx(d2.mean())
    assert s["paired_d2_se_mm2"] == pytest.approx(d2.std(ddof=1) / np.sqrt(3))
    assert s["paired_d2_se_mm2"] > 0


def test_tabulate_prints_a_saved_runs_tables_again(
    results: list[dict[str, object]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "results.json"
    summary = honesty.summarise(results)
    honesty.save(path, honesty.machine(), {"runs": 3, "families": "optical"}, 12.0, results, summary)
    assert honesty.main(["--tabulate", str(path)]) == 0
    out = capsys.readouterr().out
    assert honesty.table(honesty.summarise(results)) in out
    assert "--runs 3 --families optical" in out and "wall time 12 s" in out


def test_tabulate_names_a_file_that_is_no_saved_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "other.json"
    path.write_text('{"runs": []}')
    assert honesty.main(["--tabulate", str(path)]) == 1
    err = capsys.readouterr().err
    assert str(path) in err and "not a results file" in err and "machine" in err


def test_compare_pairs_two_saved_runs_by_family_and_index(
    results: list[dict[str, object]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before, after = tmp_path / "before.json", tmp_path / "after.json"
    honesty.save(before, honesty.machine(), {"runs": 3, "families": "optical"}, 12.0, results, {})
    # The second estimator: run 0 twice as far off and now outside, run 2 not run at all.
    changed = [dict(results[0], err_mm=2.0 * float(results[0]["err_mm"]), covered=False), results[1]]  # type: ignore[arg-type]
    honesty.save(after, honesty.machine(), {"runs": 3, "families": "optical"}, 12.0, changed, {})
    assert honesty.main(["--compare", str(before), str(after)]) == 0
    (row,) = honesty.compare(
        {"runs": results, "machine": {}, "args": {}}, {"runs": changed, "machine": {}, "args": {}}
    )
    e0 = float(results[0]["err_mm"])  # type: ignore[arg-type]
    assert row["paired"] == 2
    assert row["scale_before"] == pytest.approx(np.median([r["robust_scale"] for r in results[:2]]))
    assert row["d2_mm2"] == pytest.approx((4.0 * e0**2 - e0**2) / 2)
    assert row["went_outside"] == int(bool(results[0]["covered"])) and row["went_inside"] == 0
    out = capsys.readouterr().out
    assert "| optical | 2 |" in out and str(before) in out and str(after) in out


def test_compare_names_a_file_that_is_no_saved_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good, bad = tmp_path / "good.json", tmp_path / "bad.json"
    honesty.save(good, honesty.machine(), {"runs": 0}, 0.0, [], {})
    bad.write_text("[1, 2]")
    assert honesty.main(["--compare", str(good), str(bad)]) == 1
    assert str(bad) in capsys.readouterr().err
