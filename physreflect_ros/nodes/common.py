"""Shared pieces of the thin node adapters: QoS by stream, typed parameters, topic names, spinning."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from physreflect_ros.graph.launcher import PARENT_PID_ENV
from physreflect_ros.graph.params import Param

# QoS by stream: sensors best effort and shallow; decisions reliable; configuration latched
SENSOR_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST)
RELIABLE_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
# depth 10: several statuses can be published within one step (stage, end), none may be overwritten
LATCHED_QOS = QoSProfile(
    depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
)

# state, executed segment and step report: the reflector needs all three of every step to emit its
# Transition, and the sampler waits for that Transition before it samples the next step. Kept for
# late joiners (transient local), because a reflector whose subscriptions matched only after step 0
# was published never emitted step 0 and the episode stalled. Volatile subscribers (sampler,
# recorder, a user's tools) match these publishers as usual; the reflector subscribes with both
# durabilities (STEP_DATA_SUB_QOS), so a user's own volatile StepReport publisher still reaches it.
STEP_DATA_QOS = QoSProfile(
    depth=50, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
)
STEP_DATA_SUB_QOS = (STEP_DATA_QOS, RELIABLE_QOS)
# camera perception's RGB-D frames (MBs each): reliable so every observation's frame arrives in
# simulation, shallow so a slow reader costs a few frames of memory, not a queue of them
RGBD_QOS = QoSProfile(depth=8, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)


class Topics:
    """Topic names of the graph (relative, so a namespace moves the whole graph)."""

    JOINT_STATES = "joint_states"
    WRENCH = "wrist_wrench"
    OBJECT_POSES = "object_poses"
    IMAGE_OVERHEAD = "camera/overhead/image_raw"
    IMAGE_WRIST = "camera/wrist/image_raw"
    # the RGB-D camera of camera perception, named as realsense2_camera names its streams
    CAMERA_COLOR = "camera/overhead/color/image_raw"
    CAMERA_DEPTH = "camera/overhead/aligned_depth_to_color/image_raw"
    CAMERA_INFO = "camera/overhead/color/camera_info"
    CAMERA_POSE = "camera/overhead/pose"  # PoseStamped, latched: the optical frame in the base frame
    TAG_MAP = "camera/overhead/tag_map"  # std_msgs/String JSON, latched: which tag is where, per episode
    ESTIMATED_POSES = "perception/object_poses"  # PoseArray: the camera's estimate of every tagged object
    OBSERVATION = "physreflect/observation"
    STATE = "physreflect/state"
    CANDIDATES = "physreflect/candidates"
    ENERGY = "physreflect/energy"
    RESAMPLE = "physreflect/resample_request"
    ACTION = "physreflect/action_segment"
    STEP_REPORT = "physreflect/step_report"
    TRANSITION = "physreflect/transition"
    GUIDANCE = "physreflect/guidance"
    EPISODE_STATUS = "physreflect/episode_status"
    EPISODE_COMMAND = "physreflect/episode_command"
    POLICY_LATENCY = "physreflect/policy_latency"


class ParameterError(ValueError):
    """A node parameter has a bad value; the message names it."""


def descriptor(p: Param) -> ParameterDescriptor:
    """The rcl ParameterDescriptor of a declaration (ranges are enforced by rcl on set as well)."""
    desc = ParameterDescriptor(name=p.name, description=p.description)
    if isinstance(p.default, bool):
        desc.type = ParameterType.PARAMETER_BOOL
    elif isinstance(p.default, int):
        desc.type = ParameterType.PARAMETER_INTEGER
        if p.low is not None and p.high is not None:
            desc.integer_range = [IntegerRange(from_value=int(p.low), to_value=int(p.high), step=0)]
    elif isinstance(p.default, float):
        desc.type = ParameterType.PARAMETER_DOUBLE
        if p.low is not None and p.high is not None:
            desc.floating_point_range = [FloatingPointRange(from_value=float(p.low), to_value=float(p.high), step=0.0)]
    elif isinstance(p.default, str):
        desc.type = ParameterType.PARAMETER_STRING
        if p.choices:
            desc.additional_constraints = "one of: " + ", ".join(p.choices)
    elif isinstance(p.default, list):
        desc.type = ParameterType.PARAMETER_STRING_ARRAY
    return desc


def declare_parameters(node: Node, params: Sequence[Param]) -> dict[str, Any]:
    """Declare every parameter with its descriptor, validate the values, return them by name."""
    values: dict[str, Any] = {}
    for p in params:
        try:
            value = node.declare_parameter(p.name, p.default, descriptor(p)).value
        except Exception as exc:  # rclpy raises InvalidParameterValueException / type errors
            msg = f"{node.get_name()}: parameter {p.name!r}: {exc}"
            raise ParameterError(msg) from exc
        bad = p.problem(value)
        if bad:
            msg = f"{node.get_name()}: parameter {p.name!r} {bad}"
            raise ParameterError(msg)
        values[p.name] = value
    return values


# which executor run_node spins: "static" (nodes.executor.StaticWaitSetExecutor, the default) or
# "rclpy" (rclpy's SingleThreadedExecutor, to compare or to rule the executor out)
EXECUTOR_ENV = "PHYSREFLECT_EXECUTOR"
EXECUTORS = ("static", "rclpy")


def make_executor(node: Node | None = None) -> Executor:
    """The executor named by $PHYSREFLECT_EXECUTOR; a node's `spin_batch_s` attribute (s) lets the
    static executor gather messages before each wait (for nodes off the decision loop's path)."""
    kind = os.environ.get(EXECUTOR_ENV, "") or "static"
    if kind not in EXECUTORS:
        msg = f"${EXECUTOR_ENV} must be one of {list(EXECUTORS)}, got {kind!r}"
        raise ParameterError(msg)
    if kind == "rclpy":
        return SingleThreadedExecutor()
    from physreflect_ros.nodes.executor import StaticWaitSetExecutor

    return StaticWaitSetExecutor(batch_s=float(getattr(node, "spin_batch_s", 0.0) or 0.0))


PARENT_CHECK_S = 1.0


def exit_with_launcher() -> threading.Thread | None:
    """When started by our launcher, end this process like on SIGTERM once the launcher is gone.

    A launcher killed with SIGKILL cannot stop its nodes; they would keep running on its DDS domain
    (and an orphaned driver would feed joint_states to the next graph that picks that domain). The
    SIGTERM goes through the usual shutdown, so a recorder still closes its bag.
    """
    text = os.environ.get(PARENT_PID_ENV, "")
    if not text.isdigit():
        return None
    parent = int(text)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_CHECK_S)
        os.kill(os.getpid(), signal.SIGTERM)

    t = threading.Thread(target=watch, name="launcher-watch", daemon=True)
    t.start()
    return t


def run_node(factory: Callable[[], Node], args: list[str] | None = None) -> int:
    """Jazzy shutdown idiom around one node; a bad parameter exits 2 with the message, not a traceback."""
    rclpy.init(args=args)
    exit_with_launcher()
    node: Node | None = None
    executor: Executor | None = None
    code = 0
    try:
        node = factory()
        executor = make_executor(node)
        executor.add_node(node)
        executor.spin()
    except ParameterError as exc:
        print(f"[error] {exc}", file=sys.stderr, flush=True)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if executor is not None and node is not None:
            # before destroy_node: the static executor holds the node's handles while it has a wait set
            executor.remove_node(node)
        if node is not None:
            close = getattr(node, "close", None)
            if callable(close):
                close()
            node.destroy_node()
        rclpy.try_shutdown()
        if executor is not None:
            # last: it destroys the SIGINT guard condition, which rclpy's signal thread may still be
            # triggering right after a signal (destroying it earlier segfaulted 1 exit in 4)
            executor.shutdown()
    return code


def stamp_now(node: Node) -> Any:
    """builtin_interfaces/Time of the node's clock now."""
    return node.get_clock().now().to_msg()


# commands must not be displaced from a reader's history by a flood on the same topic
COMMAND_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
# the QoS of a topic by its kind, as the recorder's and the monitor's topic tables name it
QOS_BY_KIND = {"sensor": SENSOR_QOS, "reliable": RELIABLE_QOS, "latched": LATCHED_QOS, "command": COMMAND_QOS}


class EarlyMessages:
    """Messages of an episode whose START status has not arrived yet, kept (bounded) until it does.

    Nothing orders delivery across topics: a node can get the first command or candidate set of a
    new episode before the episode manager's START reaches it. Dropping it leaves the step
    undecided and the arm holding for good; keeping a few and handing them back at START does not.
    """

    def __init__(self, limit: int = 8) -> None:
        self.limit = limit
        self._held: list[Any] = []

    def hold(self, msg: Any) -> bool:
        """Keep msg if there is room; False when full (the caller rejects it as usual)."""
        if len(self._held) >= self.limit:
            return False
        self._held.append(msg)
        return True

    def release(self, episode_id: int) -> tuple[list[Any], list[Any]]:
        """(held messages of episode_id, held messages of other episodes) and forget them all."""
        held, self._held = self._held, []
        return [m for m in held if m.episode_id == episode_id], [m for m in held if m.episode_id != episode_id]


class RejectLog:
    """Counts rejected inputs per kind and logs them, throttled so a flood cannot stall the node.

    The first `burst` rejections of each reason (the reason text with its numbers removed) are
    logged one by one; after that at most one line per `period_s` with the number suppressed
    meanwhile. Counts per kind stay exact either way.
    """

    def __init__(self, node: Node, burst: int = 20, period_s: float = 1.0) -> None:
        self.node = node
        self.burst = burst
        self.period_s = period_s
        self.counts: dict[str, int] = {}
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._seen: dict[str, int] = {}

    @property
    def total(self) -> int:
        """All rejections so far."""
        return sum(self.counts.values())

    def __call__(self, kind: str, reason: str) -> None:
        """Count one rejection of `kind` and log its reason (throttled)."""
        import re
        import time

        n = self.counts.get(kind, 0) + 1
        self.counts[kind] = n
        key = kind + ":" + re.sub(r"[-+.\d]+", "#", reason)
        seen = self._seen.get(key, 0) + 1
        self._seen[key] = seen
        now = time.monotonic()
        if seen > self.burst and now - self._last.get(key, 0.0) < self.period_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        self._last[key] = now
        extra = self._suppressed.pop(key, 0)
        more = f" ({extra} more since the last report)" if extra else ""
        self.node.get_logger().warning(f"rejected {kind} (#{n}): {reason}{more}")


def subscribe(node: Node, msg_type: Any, topic: str, callback: Callable[..., None], qos: QoSProfile, *,
              raw: bool = False) -> Any:
    """create_subscription without the default QoS-event handlers.

    Each default handler is one more waitable that rclpy's executor rebuilds into its wait set on
    every callback; without them the graph spends measurably less CPU per decision step.
    """
    return node.create_subscription(msg_type, topic, callback, qos, raw=raw,
                                    event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))


def advertise(node: Node, msg_type: Any, topic: str, qos: QoSProfile) -> Any:
    """create_publisher without the default QoS-event handlers (see subscribe)."""
    return node.create_publisher(msg_type, topic, qos,
                                 event_callbacks=PublisherEventCallbacks(use_default_callbacks=False))


class ManagedNode(LifecycleNode):
    """A lifecycle node that allocates its resources (models, simulator, bag) in on_configure.

    With the `autostart` parameter (default true) it configures and activates itself right after
    start-up, so the graph needs no lifecycle manager; with autostart false a manager (or
    `ros2 lifecycle set`) drives it. Subclasses implement `setup()` and may override `teardown()`.
    """

    def __init__(self, node_name: str, params: Sequence[Param]) -> None:
        super().__init__(node_name)
        self.params = declare_parameters(self, params)
        if self.params.get("autostart", True):
            self._autostart = self.create_timer(0.0, self._start_once)

    def _start_once(self) -> None:
        self.destroy_timer(self._autostart)
        self._configure_error = ""
        self.trigger_configure()
        if self._configure_error:
            # autostarted: nobody would retry, so end the process and let the launcher report it
            raise SystemExit(1)
        self.trigger_activate()

    def setup(self) -> None:
        """Allocate resources, create publishers/subscriptions/timers (raise to fail configure)."""

    def teardown(self) -> None:
        """Free what setup allocated."""

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Run setup(); a failure is logged and the node stays unconfigured."""
        try:
            self.setup()
        except ParameterError:
            raise
        except Exception as exc:
            self._configure_error = str(exc)
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Run teardown()."""
        self.teardown()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Run teardown()."""
        self.teardown()
        return TransitionCallbackReturn.SUCCESS
