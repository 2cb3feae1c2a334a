"""tools.code_digest: what runs counts, comments and docstrings do not."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

from tools.code_digest import FLIGHT_CODE, REPO_ROOT, code_digest, commit_digest, flight_files, stamp


def _copy(dst: Path) -> Path:
    for name in FLIGHT_CODE:
        src = REPO_ROOT / name
        if src.is_dir():
            shutil.copytree(src, dst / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            (dst / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(src, dst / name)
    return dst


def test_the_digest_counts_code_not_comments_or_docstrings(tmp_path: Path) -> None:
    root = _copy(tmp_path / "tree")
    base = code_digest(root)
    assert base == code_digest(REPO_ROOT) and len(base) == 16
    files = flight_files(root)
    assert {f.relative_to(root).parts[0] for f in files} == {"smpc_offboard", "mock_vehicle", "tools"}
    guide = root / "smpc_offboard/core/control/guide.py"
    text = guide.read_text()
    guide.write_text(text.replace('"""A guide path', '"""A guide path, reworded', 1) + "\n# a comment\n")
    assert code_digest(root) == base                                  # a docstring and a comment
    guide.write_text(text.replace("SWEEP_MAX_S = 4.0", "SWEEP_MAX_S = 4.5"))
    assert code_digest(root) != base                                  # a constant
    guide.write_text(text)
    assert code_digest(root) == base
    (root / "tools/scoring.py").write_text((root / "tools/scoring.py").read_text() + "\nX = 1\n")
    assert code_digest(root) != base                                  # what scores a flight counts too


def test_a_moved_file_changes_the_digest(tmp_path: Path) -> None:
    root = _copy(tmp_path / "tree")
    base = code_digest(root)
    (root / "mock_vehicle/world.py").rename(root / "mock_vehicle/world2.py")
    assert code_digest(root) != base


def test_results_of_a_clean_commit_are_stamped_with_its_digest(tmp_path: Path) -> None:
    head = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                          check=True).stdout.strip()
    changed = subprocess.run(["git", "-C", str(REPO_ROOT), "status", "--porcelain", "--", *FLIGHT_CODE],
                             capture_output=True, text=True, check=True).stdout.strip()
    at_head = commit_digest(head)
    if not changed:                        # a clean checkout (CI's): its commit's tree is what is here
        assert at_head == code_digest()
    f = tmp_path / "r.jsonl"
    rows = [{"key": "a", "seed": 1, "commit": head}, {"key": "a", "seed": 2, "commit": head + "+dirty"},
            {"key": "a", "seed": 3, "commit": head, "code": "ffffffffffffffff"}]
    f.write_text("\n".join(json.dumps(r) for r in rows) + "\n" + '{"torn": \n[1, 2]\n')
    assert stamp(f) == (1, 1)
    lines = f.read_text().splitlines()
    back = [json.loads(x) for x in lines[:3]]
    assert [r.get("code") for r in back] == [at_head, None, "ffffffffffffffff"]
    assert lines[3:] == ['{"torn": ', "[1, 2]"]                      # kept as they were
    assert len(commit_digest("f9cc6e0~1")) == 16                      # a commit from before tools/fleet_sim.py
