"""Refresh the tables of docs/results.md from the fragments `make results` writes
(docs/results/NAME.md): everything between `<!-- table:NAME -->` and `<!-- end -->` is
replaced; the words around the tables are the authors'.

    python -m tools.results_doc [docs/results.md]
"""

from __future__ import annotations

import re
import sys
from pathlib import Path


def refresh(doc: Path) -> list[str]:
    text = doc.read_text()
    done = []

    def table(m: re.Match[str]) -> str:
        frag = doc.parent / "results" / f"{m.group(1)}.md"
        if not frag.exists():
            return m.group(0)
        done.append(m.group(1))
        return f"<!-- table:{m.group(1)} -->\n{frag.read_text().strip()}\n<!-- end -->"

    doc.write_text(re.sub(r"<!-- table:([\w-]+) -->.*?<!-- end -->", table, text, flags=re.S))
    return done


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    doc = Path(args[0] if args else "docs/results.md")
    for name in refresh(doc):
        print(f"{doc}: {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
