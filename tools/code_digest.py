"""The code that flies and scores a simulated flight, as one digest: half of a result's key.

A result is keyed by its complete configuration (tools.experiments.Setting.key) and by this:
a hash of the abstract syntax trees of every Python file of the package, the mock and the
tools that fly a flight and score it (FLIGHT_CODE), with their docstrings dropped, so that a
comment or a docstring edited does not count and any change to what runs does (the trees are
Python's own, ast.dump's: another interpreter version may give another digest). A result
flown at other code is stale: a sweep flies it again, and the tables say how many of theirs
were flown at the code of now.

    python -m tools.code_digest [ROOT]              # the digest of a checkout (default: this one)
    python -m tools.code_digest --stamp FILE.jsonl   # give results flown at a clean commit its digest

Results recorded before the digest was (they name only their git commit) are given the digest of
their commit's tree by `--stamp`, where the commit is clean; one flown with uncommitted changes
(`+dirty`) cannot be told and stays without (old, flown again).
"""

from __future__ import annotations

import ast
import hashlib
import json
import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
# what a flight runs (the package, the mock, the simulators and the world generator) and what
# scores it; the experiment's own bookkeeping is not among them (its settings are in the key)
# (tools/__init__.py pins the numeric environment; tools.scoring also makes each row's figures)
FLIGHT_CODE = ("smpc_offboard", "mock_vehicle", "tools/__init__.py", "tools/sim.py", "tools/fleet_sim.py",
               "tools/worlds.py", "tools/scoring.py")


def flight_files(root: Path = REPO_ROOT) -> list[Path]:
    """FLIGHT_CODE's Python files under root, sorted by their path relative to it."""
    out: list[Path] = []
    for name in FLIGHT_CODE:
        p = root / name
        out += sorted(p.rglob("*.py")) if p.is_dir() else [p] if p.exists() else []
    return sorted(out, key=lambda f: f.relative_to(root).as_posix())


def _without_docstrings(tree: ast.Module) -> ast.Module:
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return tree


def code_digest(root: Path = REPO_ROOT) -> str:
    """16 hex digits of the flight code's syntax trees under root (their relative paths too)."""
    h = hashlib.sha256()
    for f in flight_files(root):
        h.update(f.relative_to(root).as_posix().encode() + b"\0")
        h.update(ast.dump(_without_docstrings(ast.parse(f.read_text(), filename=str(f)))).encode() + b"\0")
    return h.hexdigest()[:16]


def commit_digest(commit: str, repo: Path = REPO_ROOT) -> str:
    """The digest of a commit's tree (its flight code, exported by git archive; of the paths
    it has: an old commit may lack one)."""
    have = subprocess.run(["git", "-C", str(repo), "ls-tree", "--name-only", commit, "--", *FLIGHT_CODE],
                          check=True, capture_output=True, text=True, timeout=60).stdout.split()
    with tempfile.TemporaryDirectory() as tmp:
        tar = Path(tmp) / "tree.tar"
        subprocess.run(["git", "-C", str(repo), "archive", "--format=tar", "-o", str(tar), commit, *have],
                       check=True, capture_output=True, timeout=60)
        with tarfile.open(tar) as tf:
            tf.extractall(Path(tmp) / "tree", filter="data")
        return code_digest(Path(tmp) / "tree")


def stamp(path: Path, repo: Path = REPO_ROOT) -> tuple[int, int]:
    """Give each result of a JSONL file without a digest its clean commit's; (stamped, left).
    The file is replaced whole: not while a sweep appends to it."""
    lines = path.read_text().splitlines()
    digests: dict[str, str] = {}
    out, stamped, left = [], 0, 0
    for line in lines:
        try:
            r = json.loads(line)
        except ValueError:
            out.append(line)
            continue
        if not isinstance(r, dict):
            out.append(line)
            continue
        commit = r.get("commit") or ""
        if "code" not in r and "key" in r:
            if len(commit) == 40 and all(c in "0123456789abcdef" for c in commit):
                if commit not in digests:
                    digests[commit] = commit_digest(commit, repo)
                r = {**r, "code": digests[commit]}
                line, stamped = json.dumps(r), stamped + 1
            else:
                left += 1
        out.append(line)
    tmp = path.with_name(path.name + ".stamping")
    tmp.write_text("\n".join(out) + "\n")
    os.replace(tmp, path)
    return stamped, left


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["--stamp"]:
        for f in args[1:]:
            n, left = stamp(Path(f))
            print(f"{f}: {n} results given their commit's digest, {left} left without (a dirty or no commit)")
        return 0
    print(code_digest(Path(args[0]) if args else REPO_ROOT))
    return 0


if __name__ == "__main__":
    sys.exit(main())
