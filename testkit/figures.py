"""How the benchmarks put a sample of measurements into a line or a JSON field."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def percentiles_text(values: Sequence[float]) -> str:
    """'p50 / p95 / p99 / max' to two decimals ('n/a' for none)."""
    a = np.asarray(values)
    if a.size == 0:
        return "n/a"
    return " / ".join(f"{np.percentile(a, q):.2f}" for q in (50, 95, 99)) + f" / {a.max():.2f}"


def p50_p99(values: Sequence[float] | np.ndarray) -> dict[str, float]:
    """{"p50": median, "p99": 99th percentile} of values."""
    return {"p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99))}
