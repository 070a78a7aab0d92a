"""Offline verbs: solve, calibrate-tip, simulate (filled in with the batch estimator)."""

from __future__ import annotations

import argparse
from typing import Any


def add_parsers(sub: Any) -> None:
    del sub


def _unused(args: argparse.Namespace) -> int:
    return 0
