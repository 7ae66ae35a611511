"""Run a command for as long as the process that started this guard lives (stdlib only).

    python -I runtime/_server_guard.py PARENT_PID LIFELINE_FD GRACE_S -- COMMAND...

:class:`runtime.prefect_server.LocalPrefectServer` starts ``prefect server start`` through this
guard, in a new session, so that a SIGKILLed ``gnmap`` command does not leave its server (and
anything the server spawns) running. The guard is the leader of the process group; the command
and its descendants share that group. The guard stops the group (SIGTERM, then SIGKILL after
``GRACE_S``) when

* ``LIFELINE_FD``, the read end of a pipe whose only write end the parent holds, reads EOF: the
  kernel closes that end when the parent exits, however it exits (SIGKILL included);
* its parent PID is no longer ``PARENT_PID`` (it was reparented): covers a write end that leaked
  into a child forked without exec, which would keep the pipe open;
* it receives SIGTERM, SIGINT or SIGHUP (the parent's normal stop);
* or the command exits by itself (the guard then exits with the command's status).

With ``PARENT_PID`` 0 (and ``LIFELINE_FD`` -1) the guard has no parent to follow: it runs a
background server (``gnmap server start``) until it is signalled, and still stops the whole group.

Why not ``prctl(PR_SET_PDEATHSIG)`` in the child: it is Linux-only, covers only the direct child
(not the processes it spawns), and fires when the parent *thread* that forked it exits, so a
server started from a worker thread would die with that thread.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time

POLL_S = 0.5


def _parent_gone(parent_pid: int, lifeline: int) -> bool:
    if parent_pid == 0:  # a background server: only a signal or the command's own exit stops it
        time.sleep(POLL_S)
        return False
    if os.getppid() != parent_pid:
        return True
    readable, _, _ = select.select([lifeline], [], [], POLL_S)
    return bool(readable) and not os.read(lifeline, 1)  # EOF: every write end is closed


def _others_in_group() -> bool:
    """Whether a live process other than this guard is in its process group (Linux /proc)."""
    me, group = os.getpid(), os.getpgid(0)
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == me:
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[2]) == group and fields[0] != "Z":
            return True
    return False


def _stop_group(child: subprocess.Popen[bytes], grace_s: float) -> None:
    """SIGTERM to the whole group (this guard ignores it), then SIGKILL to the group if the
    command or anything it spawned is still there after ``grace_s`` (which ends this guard too):
    a descendant that ignores SIGTERM, or outlives the command, must not survive it."""
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    os.killpg(0, signal.SIGTERM)  # the command's descendants too, not only the command
    deadline = time.monotonic() + grace_s
    try:
        child.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        os.killpg(0, signal.SIGKILL)
    while _others_in_group() and time.monotonic() < deadline:
        time.sleep(0.1)
    if _others_in_group():
        os.killpg(0, signal.SIGKILL)


def main(argv: list[str]) -> int:
    if len(argv) < 5 or argv[3] != "--":
        print(__doc__, file=sys.stderr)
        return 2
    parent_pid, lifeline, grace_s, command = int(argv[0]), int(argv[1]), float(argv[2]), argv[4:]
    asked_to_stop = False

    def on_signal(signum: int, frame: object) -> None:
        nonlocal asked_to_stop
        asked_to_stop = True

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, on_signal)
    child = subprocess.Popen(command)  # same process group as this guard
    while child.poll() is None and not asked_to_stop and not _parent_gone(parent_pid, lifeline):
        pass
    _stop_group(child, grace_s)  # on its own exit too: leftovers of the command's group go
    code = child.returncode  # set: had the command outlived the grace, SIGKILL would have ended us too
    return code if code >= 0 else 128 - code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
