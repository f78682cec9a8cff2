"""The one reader and rewriter of the docs' generated blocks (coachlab/docblocks.py)."""

import pytest

from coachlab.docblocks import around_block, replace_block
from coachlab.teaching.experiments import reproduction


def test_replace_block_keeps_everything_outside_the_markers():
    text = "a\n<b>\nold\nmore\n</b>\nz\n<b>\nsecond\n</b>\n"
    assert replace_block(text, "<b>\n", "</b>", "new\n") == (
        "a\n<b>\nnew\n</b>\nz\n<b>\nsecond\n</b>\n"
    )
    assert around_block(text, "<b>\n", "</b>") == ("a\n", "\nz\n<b>\nsecond\n</b>\n")


@pytest.mark.parametrize("text", ["no markers", "<b> only the start", "</b> end first <b>"])
def test_a_text_without_the_block_is_refused(text):
    with pytest.raises(ValueError, match="block"):
        replace_block(text, "<b>", "</b>", "x")


def test_report_render_rewrites_every_block_once_in_order(monkeypatch):
    monkeypatch.setitem(reproduction.RENDERERS, "one", lambda d: f"ONE {d['n']}\n\n")
    monkeypatch.setitem(reproduction.RENDERERS, "two", lambda d: "TWO")
    text = (
        "# t\n<!-- report:one -->\nold 1\n<!-- /report:one -->\nmid\n"
        "<!-- report:two -->\n<!-- /report:two -->\nand\n"
        "<!-- report:one -->\nold 2\n<!-- /report:one -->\nend\n"
    )
    assert reproduction.render_text(text, {"n": 7}) == (
        "# t\n<!-- report:one -->\nONE 7\n<!-- /report:one -->\nmid\n"
        "<!-- report:two -->\nTWO\n<!-- /report:two -->\nand\n"
        "<!-- report:one -->\nONE 7\n<!-- /report:one -->\nend\n"
    )
