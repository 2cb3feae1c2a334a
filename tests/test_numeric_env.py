"""smpc_offboard.app.numeric_env: one BLAS thread everywhere; OpenBLAS and numpy held to their
AVX2 code only when a tool is asked for exact replays (SMPC_REPRODUCIBLE=1); a user's setting wins."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from smpc_offboard.app import numeric_env
from tools.procs import REPO_ROOT

VARS = (*numeric_env.THREAD_VARS, "OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES")


def cpuinfo(tmp_path: Path, flags: str) -> str:
    p = tmp_path / "cpuinfo"
    p.write_text(f"processor\t: 0\nmodel name\t: x\nflags\t\t: {flags}\n\nprocessor\t: 1\nflags\t\t: {flags}\n")
    return str(p)


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    for v in VARS:
        monkeypatch.delenv(v, raising=False)
    monkeypatch.setattr(numeric_env.platform, "machine", lambda: "x86_64")
    return monkeypatch


def test_avx2_is_read_from_the_flags(tmp_path: Path, clean_env: pytest.MonkeyPatch) -> None:
    assert numeric_env.has_avx2(cpuinfo(tmp_path, "fpu sse2 avx avx2 fma avx512f"))
    assert not numeric_env.has_avx2(cpuinfo(tmp_path, "fpu sse2 avx avx2x"))   # a word, not a substring
    assert not numeric_env.has_avx2(str(tmp_path / "missing"))
    clean_env.setattr(numeric_env.platform, "machine", lambda: "aarch64")
    assert not numeric_env.has_avx2(cpuinfo(tmp_path, "avx2"))


def test_reproducible_pins_the_kernels_on_avx2_and_keeps_a_users_choice(tmp_path: Path,
                                                                          clean_env: pytest.MonkeyPatch) -> None:
    numeric_env.pin_numerics(reproducible=True, cpuinfo=cpuinfo(tmp_path, "avx avx2 avx512f"))
    assert os.environ["OPENBLAS_CORETYPE"] == "Haswell"
    assert {"X86_V4", "AVX512_SKX", "AVX512F"} <= set(os.environ["NPY_DISABLE_CPU_FEATURES"].split())
    assert all(os.environ[v] == "1" for v in numeric_env.THREAD_VARS)
    for v in VARS:
        clean_env.delenv(v)
    clean_env.setenv("OPENBLAS_CORETYPE", "Zen")
    clean_env.setenv("OPENBLAS_NUM_THREADS", "2")
    numeric_env.pin_numerics(reproducible=True, cpuinfo=cpuinfo(tmp_path, "avx2"))
    assert os.environ["OPENBLAS_CORETYPE"] == "Zen" and os.environ["OPENBLAS_NUM_THREADS"] == "2"


def test_without_avx2_or_for_the_daemon_only_the_thread_count(tmp_path: Path, clean_env: pytest.MonkeyPatch) -> None:
    numeric_env.pin_numerics(reproducible=True, cpuinfo=cpuinfo(tmp_path, "sse2 avx"))  # Haswell would not run
    assert "OPENBLAS_CORETYPE" not in os.environ and "NPY_DISABLE_CPU_FEATURES" not in os.environ
    numeric_env.pin_numerics(reproducible=False, cpuinfo=cpuinfo(tmp_path, "avx2"))
    assert "OPENBLAS_CORETYPE" not in os.environ and os.environ["OMP_NUM_THREADS"] == "1"


def _child(code: str, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in VARS and k != numeric_env.REPRODUCIBLE_VAR}
    env.update(extra)
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, env=env, capture_output=True, text=True,
                         timeout=120, check=True)
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


SHOW = "import json, os, {mod}; print(json.dumps({{v: os.environ.get(v, '') for v in ('OPENBLAS_CORETYPE', " \
       "'OMP_NUM_THREADS')}}))"


def test_tools_and_the_daemon_keep_the_machines_kernels_unless_asked() -> None:
    """Real processes: importing `tools` or the daemon's command line pins only the thread
    count; a tool asked for exact replays pins the kernels too (on an AVX2 machine)."""
    for mod in ("tools", "smpc_offboard.app.cli"):
        assert _child(SHOW.format(mod=mod)) == {"OPENBLAS_CORETYPE": "", "OMP_NUM_THREADS": "1"}
    pinned = _child(SHOW.format(mod="tools"), SMPC_REPRODUCIBLE="1")
    assert pinned == {"OPENBLAS_CORETYPE": "Haswell" if numeric_env.has_avx2() else "", "OMP_NUM_THREADS": "1"}
