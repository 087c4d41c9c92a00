"""Exec a command that dies with its parent: ``python deathsig.py PARENT_PID CMD [ARGS...]``.

Linux's ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` survives ``execve``, so the command ``up`` starts
through this wrapper is killed by the kernel the moment ``up`` dies, even by SIGKILL (which no
handler can catch). Run by path, standard library only, so the extra start costs tens of
milliseconds and no package import. The signal fires when the *thread* that forked the child
exits, so ``up`` starts and restarts children from its main thread only.

``subprocess``'s ``preexec_fn`` could do the same without a second exec, but it is documented as
unsafe with threads, and ``up`` pumps every child's log in a thread.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1


def dying_with_this_process(argv: list[str]) -> list[str]:
    """``argv`` behind this wrapper, so that it dies with the calling process (Linux only;
    elsewhere ``argv`` unchanged). Call it, and start the command, from the thread that will
    outlive the child: the signal fires when the forking thread exits."""
    if not sys.platform.startswith("linux"):
        return list(argv)
    return [sys.executable, os.path.abspath(__file__), str(os.getpid()), *argv]


def main(argv: list[str]) -> int:
    if len(argv) < 3:
        print("usage: deathsig.py PARENT_PID CMD [ARGS...]", file=sys.stderr)
        return 2
    parent = int(argv[1])
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        print(f"deathsig: prctl failed: {os.strerror(err)}", file=sys.stderr)
        return 1
    if os.getppid() != parent:  # the parent died before prctl took effect
        return 1
    os.execvp(argv[2], argv[2:])
    return 1  # not reached


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
