"""Start every node as its own OS process, watch them, stop them cleanly (`physreflect launch`).

There are no launch/launch_ros wheels for PyPI ROS, so this is ours: each node runs as
`python -m physreflect_ros.nodes.<name> --ros-args -r __node:=<name> --params-file F ...` with the
loopback-only DDS environment. A node that dies is reported with its exit code and last log lines,
and the launcher then stops the graph, restarts the node (bounded), or carries on, per `on_death`.
"""

from __future__ import annotations

import collections
import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from physreflect_ros.rosenv import ros_env

PARENT_PID_ENV = "PHYSREFLECT_LAUNCHER_PID"  # read by nodes.common.run_node

ON_DEATH_POLICIES = ("stop", "restart", "ignore")


class LaunchError(RuntimeError):
    """The graph could not be started or a node failed under the 'stop' policy."""


@dataclass
class NodeSpec:
    """How to start one node process."""

    name: str
    module: str  # python module with main(), e.g. physreflect_ros.nodes.arm_driver
    params_files: Sequence[Path] = ()
    parameters: dict[str, object] = field(default_factory=dict)  # -p name:=value overrides
    required: bool = True  # a required node's death stops the graph under 'stop'

    def command(self) -> list[str]:
        """The argv that starts this node."""
        cmd = [sys.executable, "-m", self.module, "--ros-args", "-r", f"__node:={self.name}"]
        for f in self.params_files:
            cmd += ["--params-file", str(f)]
        for key, value in self.parameters.items():
            text = str(value).lower() if isinstance(value, bool) else str(value)
            cmd += ["-p", f"{key}:={text}"]
        return cmd


@dataclass
class NodeProcess:
    """A running (or ended) node and the tail of what it printed."""

    spec: NodeSpec
    proc: subprocess.Popen[str] | None = None
    log_path: Path | None = None
    tail: collections.deque[str] = field(default_factory=lambda: collections.deque(maxlen=40))
    restarts: int = 0
    started_at: float = 0.0
    exit_code: int | None = None
    reported: bool = False

    @property
    def alive(self) -> bool:
        """True while the OS process runs."""
        return self.proc is not None and self.proc.poll() is None


class Launcher:
    """Supervise a set of node processes."""

    def __init__(
        self,
        specs: Sequence[NodeSpec],
        *,
        log_dir: Path,
        domain_id: int | None = None,
        on_death: str = "stop",
        max_restarts: int = 3,
        stop_timeout_s: float = 5.0,
        echo: Callable[[str], None] | None = None,
    ) -> None:
        if on_death not in ON_DEATH_POLICIES:
            msg = f"on_death must be one of {ON_DEATH_POLICIES}, got {on_death!r}"
            raise LaunchError(msg)
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            msg = f"node names must be unique, got {names}"
            raise LaunchError(msg)
        self.nodes = [NodeProcess(s) for s in specs]
        self.log_dir = log_dir
        self.env = ros_env(domain_id)
        self.env["PYTHONUNBUFFERED"] = "1"
        # the arm driver's camera renders offscreen: EGL unless the user chose a GL backend
        self.env.setdefault("MUJOCO_GL", "egl")
        # nodes end themselves when this process is gone (nodes.common.run_node), so a launcher that is
        # SIGKILLed (a test timeout, an OOM kill) leaves no node running on its domain
        self.env[PARENT_PID_ENV] = str(os.getpid())
        self.on_death = on_death
        self.max_restarts = max_restarts
        self.stop_timeout_s = stop_timeout_s
        self.echo = echo or (lambda line: print(line, file=sys.stderr, flush=True))
        self.deaths: list[str] = []
        self._stopping = False

    @property
    def domain_id(self) -> int:
        """The ROS_DOMAIN_ID the graph runs in."""
        return int(self.env["ROS_DOMAIN_ID"])

    def start(self) -> None:
        """Start every node process (after clearing the shared memory killed processes left behind)."""
        from physreflect_ros import shm_guard

        self.log_dir.mkdir(parents=True, exist_ok=True)
        # ports and segments of killed processes: a later process given the same port opens them
        removed = shm_guard.clean_stale()
        if removed:
            self.echo(f"[launch] removed {removed} Fast DDS shared-memory files no live process uses "
                      "(left by killed processes)")
        for node in self.nodes:
            self._spawn(node)

    def _spawn(self, node: NodeProcess) -> None:
        node.log_path = self.log_dir / f"{node.spec.name}.log"
        log = node.log_path.open("a")
        log.write(f"--- start {time.strftime('%H:%M:%S')}: {' '.join(node.spec.command())}\n")
        log.flush()
        # own process group: Ctrl-C in the terminal reaches the launcher, which stops nodes in order
        node.proc = subprocess.Popen(
            node.spec.command(), env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, bufsize=1, start_new_session=True,
        )
        node.started_at = time.monotonic()
        node.exit_code = None
        node.reported = False
        threading.Thread(target=self._pump, args=(node, log), daemon=True, name=f"log-{node.spec.name}").start()

    @staticmethod
    def _pump(node: NodeProcess, log: object) -> None:
        proc = node.proc
        if proc is None or proc.stdout is None:
            return
        for line in proc.stdout:
            node.tail.append(line.rstrip("\n"))
            log.write(line)  # type: ignore[attr-defined]
            log.flush()  # type: ignore[attr-defined]
        log.close()  # type: ignore[attr-defined]

    def _per_node(self, read: Callable[[int], float | None]) -> dict[str, float | None]:
        """read(pid) for each live node process (None for a node that is gone or unreadable)."""
        out: dict[str, float | None] = {}
        for n in self.nodes:
            out[n.spec.name] = None
            if n.proc is not None and n.alive:
                with contextlib.suppress(OSError, IndexError, ValueError):  # the process left meanwhile
                    out[n.spec.name] = read(n.proc.pid)
        return out

    def _status_mb(self, field: str) -> dict[str, float | None]:
        """A memory field of /proc/<pid>/status (VmHWM, VmRSS, kB there) of each live node process, MiB."""

        def read(pid: int) -> float | None:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith(f"{field}:"):
                    return int(line.split()[1]) / 1024.0
            return None

        return self._per_node(read)

    def peak_rss_mb(self) -> dict[str, float | None]:
        """Peak resident memory (VmHWM) of each live node process, MiB."""
        return self._status_mb("VmHWM")

    def rss_mb(self) -> dict[str, float | None]:
        """Resident memory now (VmRSS) of each live node process, MiB."""
        return self._status_mb("VmRSS")

    def cpu_seconds(self) -> dict[str, float | None]:
        """CPU time (user + system) each live node process has used so far, s."""
        tick = os.sysconf("SC_CLK_TCK")

        def cpu(pid: int) -> float:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / tick

        return self._per_node(cpu)

    def status(self) -> list[dict[str, object]]:
        """One row per node: name, pid, alive, exit code, restarts, uptime."""
        now = time.monotonic()
        return [
            {
                "name": n.spec.name,
                "pid": n.proc.pid if n.proc else None,
                "alive": n.alive,
                "exit_code": n.proc.poll() if n.proc else None,
                "restarts": n.restarts,
                "uptime_s": round(now - n.started_at, 1) if n.alive else 0.0,
            }
            for n in self.nodes
        ]

    def poll(self) -> bool:
        """Check every node once, apply the death policy; False when the graph must stop."""
        keep_going = True
        for node in self.nodes:
            if node.proc is None or node.alive or node.reported or self._stopping:
                continue
            node.exit_code = node.proc.returncode
            node.reported = True
            time.sleep(0.05)  # let the log pump drain the last lines
            last = "\n    ".join(list(node.tail)[-10:]) or "(no output)"
            report = (
                f"node {node.spec.name} (pid {node.proc.pid}) died with exit code {node.exit_code}; "
                f"last lines:\n    {last}"
            )
            self.deaths.append(report)
            self.echo(f"[launch] {report}")
            if self.on_death == "restart" and node.restarts < self.max_restarts:
                node.restarts += 1
                self.echo(f"[launch] restarting {node.spec.name} ({node.restarts}/{self.max_restarts})")
                self._spawn(node)
            elif self.on_death == "stop" or (self.on_death == "restart" and node.spec.required):
                keep_going = False
        return keep_going

    def stop(self) -> dict[str, int | None]:
        """SIGINT every node, wait up to stop_timeout_s, then SIGKILL; return exit codes by name."""
        self._stopping = True
        for node in reversed(self.nodes):
            if node.alive and node.proc is not None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(node.proc.pid, signal.SIGINT)
        deadline = time.monotonic() + self.stop_timeout_s
        for node in self.nodes:
            if node.proc is None:
                continue
            try:
                node.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.echo(f"[launch] {node.spec.name} did not stop within {self.stop_timeout_s} s; killing it")
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(node.proc.pid, signal.SIGKILL)
                node.proc.wait(timeout=5)
        return {n.spec.name: (n.proc.returncode if n.proc else None) for n in self.nodes}

    def spin(self, until: Callable[[], bool] | None = None, period_s: float = 0.2) -> None:
        """Poll until `until()` is true, a node death stops the graph, or SIGINT/SIGTERM arrives."""
        stop_requested = threading.Event()

        def _handler(signum: int, _frame: object) -> None:
            self.echo(f"[launch] {signal.Signals(signum).name}: stopping the graph")
            stop_requested.set()

        old = {s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            while not stop_requested.is_set():
                if not self.poll():
                    raise LaunchError(self.deaths[-1] if self.deaths else "a node died")
                if until is not None and until():
                    return
                stop_requested.wait(period_s)
        finally:
            for s, h in old.items():
                signal.signal(s, h)

    def __enter__(self) -> Launcher:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
