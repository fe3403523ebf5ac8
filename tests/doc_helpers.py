"""Helpers of the tests that run or read the commands the documentation shows."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]


def doc_block(doc: str, lang: str, *, where: Callable[[str], bool], what: str) -> str:
    """The first ```lang block of ``doc`` (a path from the repository root) for which ``where(block)`` holds;
    ``what`` says which block that is in the failure message."""
    blocks = re.findall(rf"```{lang}\n(.*?)```", (REPO / doc).read_text(encoding="utf-8"), flags=re.S)
    found = [b for b in blocks if where(b)]
    assert found, f"{doc} has no ```{lang} block {what}"
    return found[0]
