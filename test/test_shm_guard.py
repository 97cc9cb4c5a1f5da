"""Fast DDS shared memory left by killed processes: what no live process uses is removed, nothing else."""

from __future__ import annotations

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
