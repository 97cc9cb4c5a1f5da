"""Eval episodes as Ray tasks: the same records as the local workers, on a Ray head this test starts.

The head is a `ray start --head --block` process of this test (2 CPUs, bound for loopback use, with
a token of its own), ended by its PID, so nothing of it outlives the test.
"""

from __future__ import annotations

import os
import secrets
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from physreflect_ros import parallel
from physreflect_ros.cli.bench import comparable
from physreflect_ros.eval import runner
from physreflect_ros.eval.records import record_key

ray = pytest.importorskip("ray")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def ray_head(tmp_path_factory: pytest.TempPathFactory):
    port = _free_port()
    # Ray 2.61 starts a head in token-authentication mode unless told otherwise, and refuses to start
    # without a token: the head and this process (its client) share one made for this test
    folder = tmp_path_factory.mktemp("ray")
    token = folder / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    saved = os.environ.get("RAY_AUTH_TOKEN_PATH")
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    log = folder / "head.log"
    exe = Path(sys.executable).with_name("ray")
    with log.open("w") as f:
        proc = subprocess.Popen([str(exe), "start", "--head", "--num-cpus", "2", "--node-ip-address", "127.0.0.1",
                                 "--port", str(port), "--include-dashboard", "false", "--disable-usage-stats",
                                 "--block"], stdout=f, stderr=subprocess.STDOUT, env=env)
    address = f"127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            assert proc.poll() is None, f"ray start exited: {log.read_text()[-2000:]}"
            try:
                parallel._check_reachable(address, timeout_s=1.0)
                break
            except parallel.ParallelError:
                time.sleep(0.5)
        else:
            pytest.fail(f"the Ray head did not come up in 120 s: {log.read_text()[-2000:]}")
        yield address
    finally:
        if ray.is_initialized():
            ray.shutdown()
        proc.terminate()  # --block: the head stops its raylet, GCS and workers on SIGTERM
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        # the head leaves its address file behind; ours only, so a later `ray.init` does not look for it
        rec = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
        if rec.is_file() and rec.read_text().strip().endswith(f":{port}"):
            rec.unlink()
        if saved is None:
            os.environ.pop("RAY_AUTH_TOKEN_PATH", None)
        else:
            os.environ["RAY_AUTH_TOKEN_PATH"] = saved


def _cfg(out: Path, **kw) -> runner.EvalConfig:
    return runner.EvalConfig(tasks=("table_busy",), variants=("base", "full"), seeds=(555,), episodes=2,
                             max_steps=8, out=out, **kw)


def test_ray_tasks_give_the_local_workers_records(ray_head: str, tmp_path: Path) -> None:
    local = runner.run_eval(_cfg(tmp_path / "local", workers=2), progress=False)
    on_ray = runner.run_eval(_cfg(tmp_path / "ray", ray=ray_head), progress=False)
    assert on_ray.n_run == local.n_run == 6
    a = {record_key(r): comparable(r) for r in local.records}
    b = {record_key(r): comparable(r) for r in on_ray.records}
    assert a == b
    assert ray.cluster_resources().get("CPU") == 2
    # the report says where the episodes ran
    sessions = runner.sessions(tmp_path / "ray")
    assert sessions[-1]["ray"] == ray_head


def test_a_job_error_on_ray_names_the_job(ray_head: str, tmp_path: Path) -> None:
    # a checkpoint that hashes (the driver's check) but does not load (the worker's)
    (tmp_path / "bad_models/full").mkdir(parents=True)
    (tmp_path / "bad_models/full/checkpoint.pt").write_bytes(b"not a checkpoint")
    cfg = runner.EvalConfig(tasks=("table_busy",), variants=("base",), seeds=(555,), episodes=1, max_steps=8,
                            out=tmp_path / "bad", ray=ray_head, models=tmp_path / "bad_models", expert=False)
    with pytest.raises(runner.EvalError, match=r"job .*table_busy.* failed"):
        runner.run_eval(cfg, progress=False)


def test_an_unreachable_cluster_is_refused_at_once() -> None:
    port = _free_port()  # nothing listens there
    t0 = time.monotonic()
    with pytest.raises(parallel.ParallelError, match=f"cannot reach the Ray cluster at 127.0.0.1:{port}"):
        parallel._check_reachable(f"127.0.0.1:{port}")
    assert time.monotonic() - t0 < 10
    with pytest.raises(parallel.ParallelError, match="expected HOST:PORT"):
        parallel._check_reachable("nonsense")
    with pytest.raises(runner.EvalConfigError, match="--ray"):
        runner.EvalConfig(ray="127.0.0.1:1", mode="graph")
