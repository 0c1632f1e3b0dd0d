"""Small text helpers for messages and summaries (a leaf: imports nothing from labelgen)."""

from __future__ import annotations


def plural(n: int, word: str) -> str:
    """``1 scene``, ``2 scenes``, ``0 scenes`` (``word`` singular; a plain ``s`` makes the plural)."""
    return f"{n} {word}" + ("" if n == 1 else "s")
