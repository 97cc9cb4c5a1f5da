"""A single-threaded executor that keeps its wait set between wakeups (rclpy 7.1.x, Jazzy).

Why: rclpy's SingleThreadedExecutor rebuilds everything for every callback it runs: it walks the
nodes' entities, enters each handle, allocates a new rcl wait set, waits, and hands one callback
out through a generator and an async Task. Measured with py-spy in the graph that is about 0.35 ms
of Python per callback, 88 % of the recorder's GIL time and 43 % of the sampler's, and the graph
runs about 20 callbacks per decision step. rclpy's EventsExecutor (experimental in this wheel)
spins at 100 % CPU when idle, ignores SIGINT and crashes on raw subscriptions.

This one collects the entities once and rebuilds only when they change (the node calls
`executor.wake()` whenever it creates or destroys one; add_node/remove_node do too). It keeps
every handle entered for as long as the wait set refers to it, so an entity destroyed in a
callback is only freed by rcl after the next rebuild, never while the wait set points at it.
rcl_wait drops the entries that are not ready, so the (cheap, C++) add_* calls are repeated before
each wait; nothing else is. After a wakeup it calls every ready callback directly, in this order:
guard conditions, timers, subscriptions (each drained: messages are taken until none is left, at
most `max_take` per wakeup), service requests, client responses, other waitables. Plain callbacks
run synchronously; coroutine callbacks and `create_task` tasks run as rclpy Tasks.

`batch_s` > 0 makes the executor sleep that long before each wait once it has had work, so that
one wakeup takes everything that arrived meanwhile. That trades latency for CPU: right for a
node off the critical path (the recorder), wrong for the decision loop.

Shutdown follows rclpy: the SIGINT/SIGTERM guard condition and the context's on_shutdown wake the
wait, after which ExternalShutdownException is raised when the context is no longer ok (and
KeyboardInterrupt comes from Python's own SIGINT handler); `shutdown()` ends `spin()`. After a
signal, call `remove_node()` (which releases the handles) before destroying the node, and
`shutdown()` only after `rclpy.try_shutdown()`: rclpy's signal thread triggers every registered
SIGINT guard condition without a lock, and destroying ours (shutdown() does) right after the
signal made 1 in 4 SIGINT exits segfault here. run_node does it in that order.
"""

from __future__ import annotations

import contextlib
import inspect
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from rclpy.exceptions import InvalidHandle
from rclpy.executors import Executor, ExternalShutdownException, TimeoutObject
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.subscription import Subscription
from rclpy.task import Future, Task
from rclpy.utilities import timeout_sec_to_nsec
from rclpy.waitable import NumberOfEntities

if TYPE_CHECKING:
    from rclpy.context import Context
    from rclpy.node import Node


@dataclass
class _Sub:
    handle: Any
    entity: Any
    msg_type: Any
    raw: bool
    with_info: bool
    is_async: bool


@dataclass
class _Plan:
    """The entities of one wait-set build and the handles they hold entered."""

    stack: ExitStack
    wait_set: Any
    subs: dict[int, _Sub]
    sub_handles: list[Any]
    timers: dict[int, Any]
    timer_handles: list[Any]
    guards: dict[int, Any]  # pointer -> GuardCondition, None for the executor's own (wake-only)
    guard_handles: list[Any]
    services: dict[int, Any]
    service_handles: list[Any]
    clients: dict[int, Any]
    client_handles: list[Any]
    waitables: list[Any]


class StaticWaitSetExecutor(Executor):
    """Runs ready callbacks in the calling thread, rebuilding its wait set only when entities change.

    :param context: the context, or None for the default one
    :param max_take: most messages taken from one subscription per wakeup (bounds a flood's hold)
    :param batch_s: sleep this long (s) before the next wait after a wakeup that had work (0 = never)
    """

    def __init__(self, *, context: Context | None = None, max_take: int = 256, batch_s: float = 0.0) -> None:
        super().__init__(context=context)
        if max_take < 1:
            msg = f"max_take must be >= 1, got {max_take}"
            raise ValueError(msg)
        if batch_s < 0:
            msg = f"batch_s must be >= 0 s, got {batch_s}"
            raise ValueError(msg)
        self.max_take = max_take
        self.batch_s = batch_s
        self._plan: _Plan | None = None
        self._dirty = True
        self._spin_lock = threading.Lock()
        self.rebuilds = 0  # wait-set builds so far (tests and benchmarks read it)
        self.wakeups = 0
        self.callbacks = 0
        self.take_errors = 0  # messages taken that rclpy could not convert (dropped, logged)
        self._take_error_logged = -1e9

    # entity bookkeeping ---------------------------------------------------------------------------
    def wake(self) -> None:
        """Something changed (an entity was created/destroyed, a future completed): rebuild, wake."""
        self._dirty = True
        super().wake()

    def add_node(self, node: Node) -> bool:
        """Add a node; its entities join the wait set at the next wait."""
        added = super().add_node(node)
        self._dirty = True
        return added

    def remove_node(self, node: Node) -> None:
        """Remove a node; its entities leave the wait set at the next wait (at once when not spinning,
        so that destroying the node afterwards frees its handles right away)."""
        self._dirty = True
        super().remove_node(node)
        self._release_if_idle()

    def shutdown(self, timeout_sec: float | None = None) -> bool:
        """End spin() and release the wait set (now, or when the spinning thread wakes)."""
        done = super().shutdown(timeout_sec)
        self._release_if_idle()
        return done

    def __del__(self) -> None:
        plan, self._plan = getattr(self, "_plan", None), None
        if plan is not None:
            with contextlib.suppress(Exception):
                plan.stack.close()
        super().__del__()

    def _release_if_idle(self) -> None:
        # a spin in progress (another thread, or a callback of this one) releases when it returns
        if self._spin_lock.acquire(blocking=False):
            try:
                self._release()
            finally:
                self._spin_lock.release()

    def _release(self) -> None:
        plan, self._plan = self._plan, None
        if plan is not None:
            plan.stack.close()  # handles destroyed meanwhile are freed here
        self._dirty = True

    def _build(self) -> _Plan:
        self._release()
        self._dirty = False
        self.rebuilds += 1
        stack = ExitStack()
        try:
            return self._build_into(stack)
        except BaseException:
            stack.close()
            raise

    def _build_into(self, stack: ExitStack) -> _Plan:
        def entered(handle: Any) -> bool:
            try:
                stack.enter_context(handle)
            except InvalidHandle:  # destroyed since the node listed it
                return False
            return True

        subs: dict[int, _Sub] = {}
        timers: dict[int, Any] = {}
        guards: dict[int, Any] = {}
        services: dict[int, Any] = {}
        clients: dict[int, Any] = {}
        waitables: list[Any] = []
        counts = NumberOfEntities()
        guard_handles: list[Any] = []
        for own in (self._guard, self._sigint_gc):
            if own is not None and entered(own.handle):
                guards[own.handle.pointer] = None  # no callback: they only wake the wait
                guard_handles.append(own.handle)
        for node in self.get_nodes():
            for sub in node.subscriptions:
                if entered(sub.handle):
                    subs[sub.handle.pointer] = _Sub(
                        sub.handle, sub, sub.msg_type, bool(sub.raw),
                        sub._callback_type is Subscription.CallbackType.WithMessageInfo,
                        inspect.iscoroutinefunction(sub.callback))
            for tmr in node.timers:
                if entered(tmr.handle):
                    timers[tmr.handle.pointer] = tmr
            for gc in node.guards:
                if entered(gc.handle):
                    guards[gc.handle.pointer] = gc
                    guard_handles.append(gc.handle)
            for srv in node.services:
                if entered(srv.handle):
                    services[srv.handle.pointer] = srv
            for cli in node.clients:
                if entered(cli.handle):
                    clients[cli.handle.pointer] = cli
            for wt in node.waitables:
                try:
                    stack.enter_context(wt)
                except InvalidHandle:
                    continue
                waitables.append(wt)
                counts += wt.get_num_entities()
        context_handle = self._context.handle
        if context_handle is None:
            msg = "the executor's context is not initialized (rclpy.init)"
            raise RuntimeError(msg)
        stack.enter_context(context_handle)
        wait_set = _rclpy.WaitSet(
            counts.num_subscriptions + len(subs), counts.num_guard_conditions + len(guards),
            counts.num_timers + len(timers), counts.num_clients + len(clients),
            counts.num_services + len(services), counts.num_events, context_handle)
        stack.callback(wait_set.destroy_when_not_in_use)
        return _Plan(
            stack, wait_set, subs, [s.handle for s in subs.values()], timers, [t.handle for t in timers.values()],
            guards, guard_handles, services, [s.handle for s in services.values()], clients,
            [c.handle for c in clients.values()], waitables,
        )

    # spinning -------------------------------------------------------------------------------------
    def spin_once(self, timeout_sec: float | None = None) -> None:
        """Wait (at most timeout_sec; None or < 0 = forever) and run every callback that is ready."""
        self._spin_once_impl(timeout_sec)

    def spin_once_until_future_complete(self, future: Future,
                                        timeout_sec: float | TimeoutObject | None = None) -> None:
        """spin_once, woken early when `future` completes."""
        future.add_done_callback(lambda _f: self.wake())
        self._spin_once_impl(timeout_sec, future.done)

    def _spin_once_impl(self, timeout_sec: float | TimeoutObject | None,
                        condition: Callable[[], bool] | None = None) -> None:
        with self._spin_lock:
            try:
                self._spin_locked(timeout_sec, condition)
            finally:
                if self._is_shutdown or not self._nodes:
                    self._release()

    def _spin_locked(self, timeout_sec: float | TimeoutObject | None,
                     condition: Callable[[], bool] | None) -> None:
        if self._is_shutdown:
            return
        self._run_tasks()
        if condition is not None and condition():
            return
        if not self._context.ok():
            raise ExternalShutdownException()
        timeout = timeout_sec.timeout if isinstance(timeout_sec, TimeoutObject) else timeout_sec
        plan = self._plan
        if plan is None or self._dirty:
            plan = self._plan = self._build()
        ws = plan.wait_set
        ws.clear_entities()
        for h in plan.sub_handles:
            ws.add_subscription(h)
        for h in plan.guard_handles:
            ws.add_guard_condition(h)
        for h in plan.timer_handles:
            ws.add_timer(h)
        for h in plan.client_handles:
            ws.add_client(h)
        for h in plan.service_handles:
            ws.add_service(h)
        for wt in plan.waitables:
            wt.add_to_wait_set(ws)
        ws.wait(timeout_sec_to_nsec(timeout))
        self.wakeups += 1
        if self._is_shutdown:
            return
        if not self._context.ok():
            raise ExternalShutdownException()
        ran = self._dispatch(plan)
        self.callbacks += ran
        if ran and self.batch_s > 0:
            time.sleep(self.batch_s)

    def _dispatch(self, plan: _Plan) -> int:
        ws = plan.wait_set
        ran = 0
        for ptr in ws.get_ready_entities("guard_condition"):
            gc = plan.guards.get(ptr)
            if gc is not None and gc.callback is not None:
                ran += 1
                self._call(gc.callback)
        # an entity created or destroyed by a callback: what is ready now is served after the rebuild
        # (subscriptions, timers and services stay ready until taken)
        for ptr in ws.get_ready_entities("timer"):
            if self._dirty:
                return ran
            tmr = plan.timers.get(ptr)
            if tmr is None or not tmr.handle.is_timer_ready():  # rcl reports cancelled timers ready
                continue
            tmr.handle.call_timer()
            if tmr.callback is not None:
                ran += 1
                self._call(tmr.callback)
        for ptr in ws.get_ready_entities("subscription"):
            sub = plan.subs.get(ptr)
            if sub is None:
                continue
            for _ in range(self.max_take):
                if self._dirty:
                    return ran
                try:
                    got = sub.handle.take_message(sub.msg_type, sub.raw)
                except RuntimeError as exc:
                    if self._shutting_down():
                        # a signal landed while we took: the end of spin, not a crash
                        raise ExternalShutdownException() from exc
                    self._take_failed(sub, exc)
                    break
                if got is None:
                    break
                ran += 1
                if sub.with_info:
                    self._call(sub.entity.callback, got[0], got[1], is_async=sub.is_async)
                else:
                    self._call(sub.entity.callback, got[0], is_async=sub.is_async)
        for ptr in ws.get_ready_entities("service"):
            if self._dirty:
                return ran
            srv = plan.services.get(ptr)
            if srv is not None:
                ran += self._serve(srv)
        for ptr in ws.get_ready_entities("client"):
            if self._dirty:
                return ran
            cli = plan.clients.get(ptr)
            if cli is not None:
                ran += self._take_response(cli)
        for wt in plan.waitables:
            if self._dirty:
                return ran
            if wt.is_ready(ws):
                ran += 1
                data = wt.take_data()
                for future in wt._futures:
                    future._set_executor(self)
                self._run_task(Task(wt.execute, (data,), executor=self))
        return ran

    def _shutting_down(self, grace_s: float = 0.2) -> bool:
        """Whether the context goes down within grace_s: after a failed take, to tell a signal from bad data.

        A SIGINT's KeyboardInterrupt can fire inside the Python code rclpy's C converter runs for a
        message; the converter then fails and pybind11 reports only "Unable to convert call argument",
        while rclpy's signal thread shuts the context down a moment later.
        """
        deadline = time.monotonic() + grace_s
        while self._context.ok():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    def _take_failed(self, sub: _Sub, exc: Exception) -> None:
        """A message rclpy took but could not hand to Python (its C converter failed): dropped, counted, logged.

        Seen once in a fresh-clone test run, at a graph's stop (pybind11's "Unable to convert call argument
        '0'": the generated converter returned NULL); it ended the node with exit code 1. One message that
        cannot be delivered must not end a node: it goes on with the next one.
        """
        from rclpy.logging import get_logger

        self.take_errors += 1
        topic = getattr(sub.entity, "topic_name", "?")
        now = time.monotonic()
        if now - self._take_error_logged >= 1.0:  # at most one line a second under a flood
            self._take_error_logged = now
            get_logger("executor").error(
                f"a message on {topic} could not be converted to Python and was dropped "
                f"({self.take_errors} so far): {exc}")

    def _call(self, callback: Callable[..., Any], *args: Any, is_async: bool = False) -> None:
        if is_async:
            self._run_task(Task(callback, args, executor=self))
        else:
            callback(*args)

    def _serve(self, srv: Any) -> int:
        request, header = srv.handle.service_take_request(srv.srv_type.Request)
        if header is None:
            return 0
        if inspect.iscoroutinefunction(srv.callback):
            async def respond() -> None:
                srv.send_response(await srv.callback(request, srv.srv_type.Response()), header)
            self._run_task(Task(respond, executor=self))
        else:
            srv.send_response(srv.callback(request, srv.srv_type.Response()), header)
        return 1

    def _take_response(self, cli: Any) -> int:
        header, response = cli.handle.take_response(cli.srv_type.Response)
        if header is None:
            return 0
        try:
            future = cli.get_pending_request(header.request_id.sequence_number)
        except KeyError:  # the request was cancelled
            return 1
        future._set_executor(self)
        future.set_result(response)
        return 1

    def _run_task(self, task: Task) -> None:
        """Run a task until it first waits; keep it for later spins if it is not done."""
        task()
        if task.done():
            exc = task.exception()
            if exc is not None:
                raise exc
            return
        with self._tasks_lock:
            self._tasks.append((task, None, None))

    def _run_tasks(self) -> None:
        """Run or resume the pending tasks (create_task, coroutine callbacks) once, before the wait.

        A task that waits on a future is resumed at every spin; the future's completion wakes the
        wait (create_task of its done callbacks triggers the executor's guard condition)."""
        with self._tasks_lock:
            if not self._tasks:
                return
            pending = [t for t, _, _ in self._tasks]
        for task in pending:
            if not task.done() and not task.executing():
                task()
        with self._tasks_lock:
            self._tasks = [e for e in self._tasks if not e[0].done()]
        for task in pending:
            if task.done() and not task.cancelled() and task.exception() is not None:
                raise task.exception()

