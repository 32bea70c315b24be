"""Text that goes into generated sources as data: comments and C string literals (no sympy here, so the
Cython wrapper's printer and a cache hit stay light)."""
from __future__ import annotations

import re


def c_string_literals(text: str, width: int = 100) -> list:
    """``text`` (ASCII) as adjacent C string literals of at most ``width`` characters of text each: quotes
    and backslashes escaped, ``?`` as ``\\?`` (no trigraph), anything outside printable ASCII as an octal
    escape."""
    pieces, cur, n = [], [], 0
    for ch in text:
        if ch in '"\\?':
            esc = "\\" + ch
        elif " " <= ch <= "~":
            esc = ch
        else:
            esc = f"\\{ord(ch):03o}" if ord(ch) < 256 else None
            if esc is None:
                raise ValueError("c_string_literals takes ASCII text")
        cur.append(esc)
        n += 1
        if n >= width:
            pieces.append('"' + "".join(cur) + '"')
            cur, n = [], 0
    if cur or not pieces:
        pieces.append('"' + "".join(cur) + '"')
    return pieces


def comment_safe(text: str) -> str:
    """Text that can stand inside a C block comment."""
    return re.sub(r"[^A-Za-z0-9_./ \[\]();,:=+-]", "?", text).replace("*/", "?/")
