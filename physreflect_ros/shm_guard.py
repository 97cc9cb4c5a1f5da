"""Fast DDS shared memory left behind by killed processes: clean it, and release port locks it holds.

With ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, rmw_fastrtps always adds Fast DDS's shared-memory
transport (rmw_fastrtps_shared_cpp/src/participant.cpp: use_builtin_transports = false, then a
SharedMemTransportDescriptor and a UDPv4 one), whatever FASTDDS_BUILTIN_TRANSPORTS says. Each
listening port is a segment in /dev/shm with a POSIX named semaphore as its mutex
(sem.fastrtps_port<N>_mutex). A process SIGKILLed while it holds that mutex (a test's kill -9, a
launcher's kill after its stop bound, the OOM killer) leaves it locked for good: every later process
that sends to port N, or opens it, spins in Fast DDS's asynchronous writer thread (`dds.asyn`) and
the graph never comes up, or never ends. This was the graph tests' intermittent hang
(docs/experiments.md): posting the stale semaphore by hand let the hung graph go on at once.

Two remedies, both used by graph.launcher.Launcher:
- `clean_stale(...)`: remove every Fast DDS port and segment that no live process maps or holds open
  and that is older than a few seconds (what `fastdds shm clean` does for segments, extended to the
  ports and semaphores it leaves).
- `PortLockWatchdog`: a thread that releases (sem_post) a port mutex found locked for `stale_s`
  in a row. A live process holds it only while it opens or closes the port, for microseconds.
No rclpy here: it runs before a node's first participant exists.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import re
import threading
import time
from collections.abc import Callable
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


class _Sem:
    """sem_open / sem_getvalue / sem_post / sem_close of glibc, by name."""

    def __init__(self) -> None:
        lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        self.open = lib.sem_open
        self.open.restype = ctypes.c_void_p
        self.open.argtypes = [ctypes.c_char_p, ctypes.c_int]
        self.getvalue = lib.sem_getvalue
        self.getvalue.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_int)]
        self.post = lib.sem_post
        self.post.argtypes = [ctypes.c_void_p]
        self.close = lib.sem_close
        self.close.argtypes = [ctypes.c_void_p]

    def value(self, name: str) -> tuple[int, ctypes.c_void_p] | None:
        """(value, handle) of an existing named semaphore, None if it is gone; the caller closes."""
        h = self.open(("/" + name).encode(), 0)
        if not h or h == ctypes.c_void_p(-1).value:  # SEM_FAILED
            return None
        v = ctypes.c_int(0)
        if self.getvalue(h, ctypes.byref(v)) != 0:
            self.close(h)
            return None
        return v.value, h


class PortLockWatchdog(threading.Thread):
    """Release Fast DDS port mutexes left locked by a killed process (see the module docstring)."""

    def __init__(self, shm_dir: Path = SHM_DIR, period_s: float = 0.5, stale_s: float = 2.0,
                 echo: Callable[[str], None] | None = None) -> None:
        super().__init__(daemon=True, name="shm-port-watchdog")
        self.shm_dir = shm_dir
        self.period_s = period_s
        self.polls = max(2, round(stale_s / period_s))
        self.echo = echo or (lambda _m: None)
        self.released: list[str] = []
        self._stop_event = threading.Event()
        self._locked_for: dict[str, int] = {}
        self._sem = _Sem()

    def stop(self) -> None:
        """End the thread at its next poll."""
        self._stop_event.set()

    def poll(self) -> None:
        """One look at every port mutex; release the ones locked for `polls` looks in a row."""
        try:
            names = [n for n in os.listdir(self.shm_dir) if n.startswith("sem.fastrtps_port") and n.endswith("_mutex")]
        except OSError:
            return
        seen = set()
        for n in names:
            name = n[len("sem."):]
            got = self._sem.value(name)
            if got is None:
                continue
            value, handle = got
            try:
                seen.add(name)
                if value > 0:
                    self._locked_for.pop(name, None)
                    continue
                k = self._locked_for.get(name, 0) + 1
                self._locked_for[name] = k
                if k >= self.polls:
                    self._sem.post(handle)
                    self._locked_for.pop(name, None)
                    self.released.append(name)
                    self.echo(f"[shm] released Fast DDS port lock {name}: locked for "
                              f"{k * self.period_s:.1f} s, left by a process killed while it held it")
            finally:
                self._sem.close(handle)
        for name in set(self._locked_for) - seen:
            self._locked_for.pop(name, None)

    def run(self) -> None:
        """Poll until stopped."""
        while not self._stop_event.wait(self.period_s):
            self.poll()


_WATCHDOG: PortLockWatchdog | None = None
_WATCHDOG_LOCK = threading.Lock()


def ensure_watchdog(echo: Callable[[str], None] | None = None) -> PortLockWatchdog:
    """This process's PortLockWatchdog, started on first use (one per process is enough)."""
    global _WATCHDOG  # noqa: PLW0603 - one thread per process, started lazily
    with _WATCHDOG_LOCK:
        if _WATCHDOG is None or not _WATCHDOG.is_alive():
            _WATCHDOG = PortLockWatchdog(echo=echo)
            _WATCHDOG.start()
        return _WATCHDOG
