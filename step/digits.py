"""Non-negative integers written in ASCII digits: every id, step, scale and index read from a
key, a shape spec or a file. `str.isdigit` takes '²', which `int` refuses, and `int` takes
' 7', '1_0' and '٣': neither alone is the check."""

from __future__ import annotations


def natural(text: str) -> int | None:
    """The integer `text` spells in ASCII digits only, else None."""
    return int(text) if text.isascii() and text.isdigit() else None
