"""Generated blocks of the docs: the text between two marker lines, rewritten by a generator."""

from __future__ import annotations


def around_block(text: str, begin: str, end: str) -> tuple[str, str]:
    """What stands before the marker ``begin`` and after the marker ``end`` in ``text``.

    The one reader of a generated block's markers: ``coachlab report render``
    (teaching/experiments/reproduction.py), bench/report.py and bench/teaching_doc.py.

    Raises:
        ValueError: When ``text`` lacks ``begin``, or ``end`` after it.
    """
    head, has_begin, rest = text.partition(begin)
    _, has_end, tail = rest.partition(end)
    if not (has_begin and has_end):
        raise ValueError(f"no '{begin}' ... '{end}' block")
    return head, tail


def replace_block(text: str, begin: str, end: str, body: str) -> str:
    """``text`` with what stands between the markers ``begin`` and ``end`` replaced by ``body``.

    Raises:
        ValueError: When ``text`` lacks the markers.
    """
    head, tail = around_block(text, begin, end)
    return head + begin + body + end + tail
