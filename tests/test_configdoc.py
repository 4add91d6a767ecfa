"""docs/CONFIG.md is generated from the parameter dataclasses and must match them."""

from pathlib import Path

from agrinav.configdoc import config_markdown

DOC = Path(__file__).resolve().parents[1] / "docs" / "CONFIG.md"


def test_config_doc_matches_the_parameter_defaults():
    assert DOC.read_text() == config_markdown(), "docs/CONFIG.md is stale: agrinav config --doc > docs/CONFIG.md"
