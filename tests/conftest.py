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


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    """A small untrained ``lightweight_ds`` detector saved as a weights file (96-px input): what the
    detection commands load, in a second."""
    torch = pytest.importorskip("torch")
    from agrinav.perception.models import build_model, save_model

    torch.manual_seed(0)
    m = build_model("lightweight_ds", input_size=96, channels=[8, 8, 16, 16, 32], convs_per_stage=1,
                    separable=False, fpn_channels=16, head_channels=16, head_convs=1, head_norm="bn")
    p = tmp_path_factory.mktemp("m") / "tiny.pt"
    save_model(m, p, {"input_size": 96, "recipe": "test"})
    return p


@pytest.fixture(scope="session")
def confident_model(tmp_path_factory):
    """The tiny untrained detector with its class logits raised so that its boxes pass the deployment
    thresholds (an untrained model's scores stay near 0.01): what the outcome figures need to see."""
    import torch

    from agrinav.perception.models import build_model, save_model

    torch.manual_seed(0)
    m = build_model("lightweight_ds", input_size=96, channels=[8, 8, 16, 16, 32], convs_per_stage=1,
                    separable=False, fpn_channels=16, head_channels=16, head_convs=1, head_norm="bn")
    with torch.no_grad():
        m.head.cls_out.bias.fill_(0.0)  # sigmoid 0.5 before the features move it
    p = tmp_path_factory.mktemp("conf") / "confident.pt"
    save_model(m, p, {"input_size": 96, "recipe": "test"})
    return p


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
