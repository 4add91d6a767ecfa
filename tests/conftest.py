"""Shared test helpers."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


def real_data(relative: str, what: str) -> Path:
    """``$AGRINAV_DATA_DIR/relative``, or skip the test with a reason naming ``what`` is missing."""
    root = os.environ.get("AGRINAV_DATA_DIR")
    if not root:
        pytest.skip(f"AGRINAV_DATA_DIR is not set: {what} needs {relative}")
    path = Path(root) / relative
    if not path.exists():
        pytest.skip(f"{path} not found (AGRINAV_DATA_DIR={root})")
    return path
