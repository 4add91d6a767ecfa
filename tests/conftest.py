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


@pytest.fixture(autouse=True)
def _restore_logging():
    """Undo what a CLI call did to logging: ``agrinav`` installs a root handler on the ``sys.stderr`` of
    its test (capsys's stream, closed after it), which later tests would otherwise write to."""
    import logging

    loggers = [logging.getLogger()] + [logging.getLogger(n) for n in ("agrinav", "agrinav.perception")]
    saved = [(lg, list(lg.handlers), lg.level, lg.propagate) for lg in loggers]
    yield
    for lg, handlers, level, propagate in saved:
        lg.handlers[:] = handlers
        lg.setLevel(level)
        lg.propagate = propagate
