"""docs/CONFIG.md is generated from the parameter dataclasses and must match them."""

from pathlib import Path

from agrinav.configdoc import config_markdown

DOC = Path(__file__).resolve().parents[1] / "docs" / "CONFIG.md"


def test_config_doc_matches_the_parameter_defaults():
    assert DOC.read_text() == config_markdown(), "docs/CONFIG.md is stale: agrinav config --doc > docs/CONFIG.md"


def test_the_generator_keeps_headings_pipes_and_signatures_out_of_the_meanings():
    """A ``# -- section`` comment line is not the previous field's meaning, a ``|`` in a meaning does not
    split its table row, and an undocumented class shows no dataclass signature."""
    import dataclasses

    from agrinav.configdoc import class_summary, field_comments, params_table

    @dataclasses.dataclass
    class Demo:
        a: float = 1.0  # the first
        #   and its continuation
        # -- a section heading
        b: float = 2.0  # |x| limit

    assert field_comments(Demo) == {"a": "the first and its continuation", "b": "|x| limit"}
    assert params_table(Demo())[1] == "| `b` | `2` | \\|x\\| limit |"
    assert class_summary(Demo) == ""
    text = config_markdown()
    assert "-- timing" not in text and "ControllerParams(" not in text
    for line in text.splitlines():
        if line.startswith("| `"):
            assert line.replace("\\|", "").count("|") == 4, line
