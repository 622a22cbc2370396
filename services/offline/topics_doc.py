"""Keeps the tables of docs/topics.md generated from the code: the topics (services/core/topics.py)
and the per-algorithm fields (services/algorithms/registry.py). ``python -m
services.offline.topics_doc`` rewrites them in place; tests/test_topics.py fails when they drift."""

from __future__ import annotations

import re
import sys
from pathlib import Path

from services.algorithms.registry import markdown_fields
from services.core.topics import markdown_table

DOC = Path(__file__).resolve().parents[2] / "docs" / "topics.md"
SECTIONS = {"topics": markdown_table, "fields": markdown_fields}


def render(text: str) -> str:
    """``text`` with every ``<!-- NAME:begin -->...<!-- NAME:end -->`` section regenerated."""
    for name, make in SECTIONS.items():
        pat = re.compile(rf"(<!-- {name}:begin -->\n).*?(<!-- {name}:end -->)", re.S)
        if not pat.search(text):
            raise ValueError(f"{DOC}: no <!-- {name}:begin/end --> markers")
        text = pat.sub(lambda m, make=make: m.group(1) + make() + "\n" + m.group(2), text)
    return text


def main() -> int:
    DOC.write_text(render(DOC.read_text()))
    print(DOC)
    return 0


if __name__ == "__main__":
    sys.exit(main())
