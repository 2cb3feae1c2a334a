"""Refresh the tables of docs/results.md from the fragments `make results` writes
(docs/results/NAME.md): everything between `<!-- table:NAME -->` and `<!-- end -->` is
replaced; the words around the tables are the authors'. A table with no fragment is kept
as it is (a retired result: docs/results/history/) and named; so is a fragment that no
table of the document takes (a new experiment whose place the authors have to choose).

    python -m tools.results_doc [docs/results.md]
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

MARKER = re.compile(r"<!-- table:([\w-]+) -->.*?<!-- end -->", re.S)


def refresh(doc: Path) -> tuple[list[str], list[str], list[str]]:
    """(tables refreshed, tables kept for want of a fragment, fragments no table takes)."""
    text = doc.read_text()
    done: list[str] = []
    kept: list[str] = []

    def table(m: re.Match[str]) -> str:
        frag = doc.parent / "results" / f"{m.group(1)}.md"
        if not frag.exists():
            kept.append(m.group(1))
            return m.group(0)
        done.append(m.group(1))
        return f"<!-- table:{m.group(1)} -->\n{frag.read_text().strip()}\n<!-- end -->"

    doc.write_text(MARKER.sub(table, text))
    names = {m.group(1) for m in MARKER.finditer(text)}
    homeless = sorted(p.stem for p in (doc.parent / "results").glob("*.md") if p.stem not in names)
    return done, kept, homeless


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    doc = Path(args[0] if args else "docs/results.md")
    done, kept, homeless = refresh(doc)
    for name in done:
        print(f"{doc}: {name}")
    for name in kept:
        print(f"{doc}: {name} kept as it was (no {doc.parent / 'results' / name}.md)", file=sys.stderr)
    for name in homeless:
        print(f"{doc}: no <!-- table:{name} --> for {doc.parent / 'results' / name}.md", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
