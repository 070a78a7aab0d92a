"""The layers of design §2: drivers and the estimator import nothing above them, and hold no command lines."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _imports(folder: str) -> dict[str, set[str]]:
    out = {}
    for path in sorted((ROOT / folder).rglob("*.py")):
        names: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                names.add(node.module)
        out[str(path.relative_to(ROOT))] = names
    return out


def test_drivers_and_the_estimator_import_no_service_and_parse_no_command_line() -> None:
    drivers, estimator = _imports("drivers"), _imports("estimator")
    assert drivers and estimator
    for path, names in {**drivers, **estimator}.items():
        assert not any(n.startswith("seedloc.service") for n in names), path
        assert "argparse" not in names, f"{path}: command lines belong in service/"
    for path, names in estimator.items():
        assert not any(n.startswith("seedloc.drivers") for n in names), path


def test_ruff_format_owns_the_layout() -> None:
    """No hand-kept layout: `ruff format` decides every line (make lint checks the files are formatted)."""
    markers = ("fmt: " + "skip", "fmt: " + "off")  # spelled apart so that this file holds neither
    held = [
        str(p.relative_to(ROOT))
        for folder in ("drivers", "estimator", "service", "testkit", "benchmarks", "tests")
        for p in (ROOT / folder).rglob("*.py")
        if any(m in p.read_text(encoding="utf-8") for m in markers)
    ]
    assert not held
