"""`python -m tests.no_realtime MODULE ARGS...`: run `python -m MODULE ARGS` as a process that
may not raise its scheduling, as on a companion computer without CAP_SYS_NICE: drops
CAP_SYS_NICE from the capability bounding set (as root; exec then takes it from the
program), and sets RLIMIT_RTPRIO and RLIMIT_NICE to 0. Exits 3 if it cannot drop it."""

from __future__ import annotations

import ctypes
import os
import resource
import sys

PR_CAPBSET_DROP, CAP_SYS_NICE = 24, 23  # linux/prctl.h, linux/capability.h


def has_sys_nice() -> bool:
    with open("/proc/self/status") as fh:
        eff = next(int(ln.split()[1], 16) for ln in fh if ln.startswith("CapEff:"))
    return bool(eff >> CAP_SYS_NICE & 1)


def main() -> None:
    if len(sys.argv) < 2:
        sys.exit("usage: python -m tests.no_realtime MODULE ARGS...")
    libc = ctypes.CDLL(None, use_errno=True)
    dropped = libc.prctl(PR_CAPBSET_DROP, CAP_SYS_NICE, 0, 0, 0) == 0
    if not dropped and has_sys_nice():  # without CAP_SETPCAP but with CAP_SYS_NICE: cannot help
        print(f"no_realtime: cannot drop CAP_SYS_NICE: {os.strerror(ctypes.get_errno())}", file=sys.stderr)
        sys.exit(3)
    for lim in (resource.RLIMIT_RTPRIO, resource.RLIMIT_NICE):
        resource.setrlimit(lim, (0, 0))
    os.execv(sys.executable, [sys.executable, "-m", *sys.argv[1:]])


if __name__ == "__main__":
    main()
