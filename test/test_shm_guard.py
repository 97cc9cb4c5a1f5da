"""Fast DDS shared memory left by killed processes: stale files cleaned, a stale port lock released."""

from __future__ import annotations

import ctypes
import fcntl
import os
import time
from pathlib import Path

from physreflect_ros import shm_guard


def _touch(path: Path, age_s: float = 60.0) -> Path:
    path.write_bytes(b"\0" * 32)
    t = time.time() - age_s
    os.utime(path, (t, t))
    return path


def test_clean_stale_removes_only_what_no_live_process_uses(tmp_path: Path) -> None:
    stale = [_touch(tmp_path / n) for n in ("fastrtps_port7011", "fastrtps_port7011_el", "sem.fastrtps_port7011_mutex",
                                            "fastrtps_0123456789abcdef", "fastrtps_0123456789abcdef_el")]
    held_open = [_touch(tmp_path / n) for n in ("fastrtps_port7013", "sem.fastrtps_port7013_mutex")]
    locked = [_touch(tmp_path / n) for n in ("fastrtps_fedcba9876543210", "fastrtps_fedcba9876543210_el")]
    fresh = [_touch(tmp_path / "fastrtps_port7015", age_s=0.0)]
    other = _touch(tmp_path / "not_fastdds")
    with (tmp_path / "fastrtps_port7013").open("rb"), locked[1].open("ab") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # a live owner's lock file
        removed = shm_guard.clean_stale(tmp_path, min_age_s=5.0)
    assert removed == len(stale)
    assert not any(p.exists() for p in stale)
    assert all(p.exists() for p in (*held_open, *locked, *fresh, other))


def test_a_port_lock_left_by_a_killed_process_is_released() -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    sem_open = libc.sem_open
    sem_open.restype = ctypes.c_void_p
    sem_open.argtypes = [ctypes.c_char_p, ctypes.c_int, ctypes.c_uint, ctypes.c_uint]
    name = f"fastrtps_port{60000 + os.getpid() % 5000}_mutex"
    libc.sem_unlink(("/" + name).encode())
    handle = sem_open(("/" + name).encode(), os.O_CREAT | os.O_EXCL, 0o600, 0)  # created locked, nobody to post
    assert handle
    try:
        lines: list[str] = []
        dog = shm_guard.PortLockWatchdog(period_s=0.05, stale_s=0.2, echo=lines.append)
        value = ctypes.c_int(-1)
        for _ in range(3):
            dog.poll()
            libc.sem_getvalue(ctypes.c_void_p(handle), ctypes.byref(value))
            assert value.value == 0, "released too early"
        dog.poll()
        libc.sem_getvalue(ctypes.c_void_p(handle), ctypes.byref(value))
        assert value.value == 1 and name in dog.released
        assert any(name in line and "killed" in line for line in lines)
        dog.poll()  # unlocked now: nothing more to do
        assert dog.released.count(name) == 1
    finally:
        libc.sem_close(ctypes.c_void_p(handle))
        libc.sem_unlink(("/" + name).encode())
