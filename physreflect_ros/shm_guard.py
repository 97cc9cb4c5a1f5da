"""Fast DDS shared memory left behind by killed processes: remove what no live process uses.

With ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, rmw_fastrtps always adds Fast DDS's shared-memory
transport (rmw_fastrtps_shared_cpp/src/participant.cpp: use_builtin_transports = false, then a
SharedMemTransportDescriptor and a UDPv4 one), whatever FASTDDS_BUILTIN_TRANSPORTS says. Each
listening port is a segment in /dev/shm with a POSIX named semaphore as its mutex
(sem.fastrtps_port<N>_mutex), and each data segment has lock files. A process that is SIGKILLed
(a test's kill -9, a launcher's kill after its stop bound, the OOM killer) leaves its files behind:
1096 of them had piled up on this machine, and a later process that gets the same port number
opens the dead one's port and semaphore. This is hygiene, not the fix of the graph tests'
intermittent start-up hang: that one was also seen with only fresh files, a livelock between live
participants (docs/experiments.md, thirteenth session).

`clean_stale(...)` removes every Fast DDS port and segment that no live process maps or holds open
and that is older than a few seconds: what `fastdds shm clean` does for segments, extended to the
ports and semaphores it leaves. graph.launcher.Launcher runs it before it starts a graph, and the
test session at its start.
No rclpy here: it runs before a node's first participant exists.
"""

from __future__ import annotations

import contextlib
import os
import re
import time
from pathlib import Path

SHM_DIR = Path("/dev/shm")
_PORT_RE = re.compile(r"^(?:sem\.)?fastrtps_port(\d+)(?:_el|_sl|_mutex)?$")
_SEGMENT_RE = re.compile(r"^fastrtps_([0-9a-f]{16})(?:_el|_sl)?$")
_LOCK_SUFFIXES = ("_el", "_sl")


def _groups(names: list[str]) -> dict[str, list[str]]:
    """Fast DDS files grouped by the port or segment they belong to."""
    out: dict[str, list[str]] = {}
    for n in names:
        m = _PORT_RE.match(n)
        if m:
            out.setdefault(f"port{m.group(1)}", []).append(n)
            continue
        m = _SEGMENT_RE.match(n)
        if m:
            out.setdefault(f"segment{m.group(1)}", []).append(n)
    return out


def referenced(shm_dir: Path = SHM_DIR) -> set[str] | None:
    """Names under shm_dir that a live process maps or holds open; None if a process could not be read."""
    prefix = str(shm_dir).rstrip("/") + "/"
    out: set[str] = set()
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            with open(f"/proc/{pid}/maps", encoding="utf-8", errors="replace") as f:
                for line in f:
                    i = line.find(prefix)
                    if i >= 0:
                        out.add(line[i + len(prefix):].split()[0])
            for fd in os.listdir(f"/proc/{pid}/fd"):
                with contextlib.suppress(OSError):
                    target = os.readlink(f"/proc/{pid}/fd/{fd}")
                    if target.startswith(prefix):
                        out.add(target[len(prefix):].split()[0])
        except FileNotFoundError:
            continue  # it exited meanwhile
        except PermissionError:
            # a process we may not read (a container's init, another user's): a DDS participant
            # could be among them only if it runs Python or a ROS executable; then nothing is known
            if _may_use_dds(pid):
                return None
    return out


def _may_use_dds(pid: str) -> bool:
    try:
        comm = Path(f"/proc/{pid}/comm").read_text().strip().lower()
    except OSError:
        return True
    return comm.startswith("python") or "ros" in comm or "dds" in comm


def _locked(path: Path) -> bool:
    """Whether a Fast DDS lock file is flock-ed by a live process (how `fastdds shm clean` tells)."""
    import fcntl

    try:
        with path.open("ab") as f:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except OSError:
        return True


def clean_stale(shm_dir: Path = SHM_DIR, min_age_s: float = 5.0) -> int:
    """Remove Fast DDS ports and segments no live process uses; the number of files removed.

    A group (a port's segment, lock files and semaphore, or a data segment and its locks) is removed
    only when no member is mapped or open in any process, no lock file is held, and every member is
    older than min_age_s (a file just created and not mapped yet is left alone). Nothing is removed
    when some process's files cannot be read.
    """
    try:
        names = os.listdir(shm_dir)
    except OSError:
        return 0
    groups = _groups(names)
    if not groups:
        return 0
    used = referenced(shm_dir)
    if used is None:
        return 0
    now = time.time()
    removed = 0
    for members in groups.values():
        if any(n in used for n in members):
            continue
        paths = [shm_dir / n for n in members]
        try:
            if any(now - p.stat().st_mtime < min_age_s for p in paths):
                continue
        except FileNotFoundError:
            continue
        if any(_locked(p) for p in paths if p.name.endswith(_LOCK_SUFFIXES)):
            continue
        for p in paths:
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                removed += 1
    return removed
