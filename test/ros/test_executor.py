"""nodes.executor.StaticWaitSetExecutor: callbacks of every kind, rebuilds, draining, shutdown, signals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from std_msgs.msg import String
from std_srvs.srv import SetBool

from physreflect_ros.nodes.common import RELIABLE_QOS, advertise, subscribe
from physreflect_ros.nodes.executor import StaticWaitSetExecutor
from physreflect_ros.rosenv import pick_domain_id


@pytest.fixture
def ctx() -> Iterator[Context]:
    context = Context()
    rclpy.init(context=context, domain_id=pick_domain_id(os.getpid() + 7))
    yield context
    context.try_shutdown()


def _spin_until(ex: StaticWaitSetExecutor, predicate: Callable[[], bool], timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        ex.spin_once(timeout_sec=0.05)


def test_dispatches_subscriptions_and_drains_each_wakeup(ctx: Context) -> None:
    node = Node("exec_sub", context=ctx)
    got: list[str] = []
    raw: list[tuple[bytes, int]] = []
    subscribe(node, String, "chatter", lambda m: got.append(m.data), RELIABLE_QOS)
    subscribe(node, String, "chatter", lambda data, info: raw.append((data, info["publication_sequence_number"])),
              RELIABLE_QOS, raw=True)
    pub = advertise(node, String, "chatter", RELIABLE_QOS)
    ex = StaticWaitSetExecutor(context=ctx)
    ex.add_node(node)
    _spin_until(ex, lambda: pub.get_subscription_count() == 2)
    for i in range(20):
        pub.publish(String(data=f"m{i}"))
    time.sleep(0.2)  # all 20 arrive before the next wait: one wakeup takes them all
    wakeups = ex.wakeups
    _spin_until(ex, lambda: len(got) == 20 and len(raw) == 20)
    assert got == [f"m{i}" for i in range(20)]
    assert [s for _, s in raw] == list(range(1, 21))
    assert all(isinstance(d, bytes) and len(d) > 4 for d, _ in raw)
    assert ex.wakeups - wakeups <= 2, f"expected the 40 callbacks in 1-2 wakeups, took {ex.wakeups - wakeups}"
    ex.shutdown()
    node.destroy_node()


def test_timers_fire_and_a_timer_destroyed_in_its_callback_stops(ctx: Context) -> None:
    node = Node("exec_timer", context=ctx)
    ticks: list[float] = []
    once: list[int] = []

    def fire_once() -> None:
        once.append(1)
        node.destroy_timer(one)  # rebuild: the wait set must never touch the destroyed timer
        node.create_timer(0.01, lambda: ticks.append(time.monotonic()))

    one = node.create_timer(0.0, fire_once)
    ex = StaticWaitSetExecutor(context=ctx)
    ex.add_node(node)
    _spin_until(ex, lambda: len(ticks) >= 5)
    assert once == [1]
    assert ex.rebuilds >= 2
    rebuilds = ex.rebuilds
    _spin_until(ex, lambda: len(ticks) >= 10)
    assert ex.rebuilds == rebuilds, "nothing changed: no rebuild expected"
    ex.shutdown()
    node.destroy_node()


def test_guard_conditions_services_clients_and_tasks(ctx: Context) -> None:
    node = Node("exec_srv", context=ctx)
    fired: list[int] = []
    gc = node.create_guard_condition(lambda: fired.append(1))
    def answer(req: SetBool.Request, resp: SetBool.Response) -> SetBool.Response:
        resp.success, resp.message = not req.data, "negated"
        return resp

    node.create_service(SetBool, "negate", answer)
    cli = node.create_client(SetBool, "negate")
    ex = StaticWaitSetExecutor(context=ctx)
    ex.add_node(node)
    gc.trigger()
    _spin_until(ex, lambda: fired == [1])
    _spin_until(ex, cli.service_is_ready)
    future = cli.call_async(SetBool.Request(data=True))
    ex.spin_until_future_complete(future, timeout_sec=10.0)
    assert future.done(), "no service response"
    assert (future.result().success, future.result().message) == (False, "negated")

    async def coro() -> int:
        return 7

    task = ex.create_task(coro)
    _spin_until(ex, task.done)
    assert task.result() == 7
    ex.shutdown()
    node.destroy_node()


def test_spin_ends_on_executor_shutdown_and_on_context_shutdown(ctx: Context) -> None:
    node = Node("exec_stop", context=ctx)
    node.create_timer(10.0, lambda: None)
    ex = StaticWaitSetExecutor(context=ctx)
    ex.add_node(node)
    t = threading.Thread(target=ex.spin, daemon=True)
    t.start()
    time.sleep(0.2)
    ex.shutdown()
    t.join(5.0)
    assert not t.is_alive(), "spin() kept running after shutdown()"

    ex2 = StaticWaitSetExecutor(context=ctx)
    ex2.add_node(node)
    errors: list[BaseException] = []

    def spin() -> None:
        try:
            ex2.spin()
        except ExternalShutdownException as exc:
            errors.append(exc)

    t2 = threading.Thread(target=spin, daemon=True)
    t2.start()
    time.sleep(0.2)
    ctx.shutdown()
    t2.join(5.0)
    assert not t2.is_alive(), "spin() kept running after the context shut down"
    ex2.shutdown()
    node.destroy_node()


NODE_SCRIPT = """
import sys
from physreflect_ros.nodes.common import ManagedNode, Param, run_node

class N(ManagedNode):
    def setup(self):
        self.create_timer(0.01, lambda: None)
        print("active", flush=True)

    def close(self):
        print("closed", flush=True)

raise SystemExit(run_node(lambda: N("exec_signal", (Param("autostart", True, "start"),))))
"""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_run_node_autostarts_a_lifecycle_node_and_exits_cleanly_on_a_signal(sig: int, tmp_path: Path,
                                                                            ros_environ: dict[str, str]) -> None:
    script = tmp_path / "node.py"
    script.write_text(NODE_SCRIPT)
    env = {**ros_environ, "PHYSREFLECT_EXECUTOR": "static"}
    # three times: a teardown race with rclpy's signal thread crashed about 1 exit in 4
    for attempt in range(3):
        proc = subprocess.Popen([sys.executable, str(script)], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        try:
            assert proc.stdout is not None
            line = proc.stdout.readline()
            if line.strip() != "active":
                proc.kill()
                _, err = proc.communicate(timeout=10)
                pytest.fail(f"expected 'active', got {line!r}; stderr: {err[-2000:]}")
            time.sleep(0.2)
            proc.send_signal(sig)
            out, err = proc.communicate(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
        name = signal.Signals(sig).name
        assert proc.returncode == 0, f"attempt {attempt}: exit {proc.returncode} after {name}; stderr: {err[-2000:]}"
        assert "closed" in out, f"attempt {attempt}: close() did not run after {name}; stdout {out!r}"
        assert "Traceback" not in err, err[-2000:]


class _FailingTake:
    """A subscription handle whose next take gets the message and then fails like rclpy's converter once did."""

    def __init__(self, real: object, before: Callable[[], None] | None = None) -> None:
        self.real, self.before, self.armed = real, before, True

    def take_message(self, msg_type: object, raw: bool) -> object:
        got = self.real.take_message(msg_type, raw)  # type: ignore[attr-defined]
        if got is None or not self.armed:
            return got
        self.armed = False
        if self.before is not None:
            self.before()
        msg = "Unable to convert call argument '0' to Python object"
        raise RuntimeError(msg)


def _wrap_take(ex: StaticWaitSetExecutor, topic: str, before: Callable[[], None] | None = None) -> None:
    plan = ex._plan
    assert plan is not None
    sub = next(s for s in plan.subs.values() if s.entity.topic_name.endswith(topic))
    sub.handle = _FailingTake(sub.handle, before)


def test_a_message_rclpy_cannot_convert_is_dropped_and_counted_not_fatal(ctx: Context) -> None:
    # seen once in a fresh-clone run: trajectory_bridge's take_message raised pybind11's "Unable to convert
    # call argument '0'" (the generated converter returned NULL) and the node ended with exit code 1
    node = Node("exec_bad_take", context=ctx)
    got: list[str] = []
    subscribe(node, String, "bad_chatter", lambda m: got.append(m.data), RELIABLE_QOS)
    pub = advertise(node, String, "bad_chatter", RELIABLE_QOS)
    ex = StaticWaitSetExecutor(context=ctx)
    ex.add_node(node)
    try:
        pub.publish(String(data="first"))
        _spin_until(ex, lambda: got == ["first"])
        _wrap_take(ex, "bad_chatter")
        pub.publish(String(data="lost"))
        _spin_until(ex, lambda: ex.take_errors == 1)
        pub.publish(String(data="after"))
        _spin_until(ex, lambda: got == ["first", "after"])
        assert ex.take_errors == 1
        # the same failure while a signal shuts the context down: the end of spin, not an error
        _wrap_take(ex, "bad_chatter", before=ctx.shutdown)
        pub.publish(String(data="during shutdown"))
        with pytest.raises(ExternalShutdownException):
            for _ in range(200):
                ex.spin_once(timeout_sec=0.05)
        assert ex.take_errors == 1
    finally:
        ex.remove_node(node)
        node.destroy_node()
        ex.shutdown()
