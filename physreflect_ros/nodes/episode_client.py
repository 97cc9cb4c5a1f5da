"""The client side of a run: waits for the graph, starts episodes over DDS, collects their outcomes.

Used by `physreflect run` (in the CLI process) and by the graph tests. It publishes EpisodeCommand
and listens to EpisodeStatus and Transition; it never blocks inside a callback.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import rclpy
from physreflect_msgs.msg import EpisodeCommand, EpisodeStatus, Transition
from rclpy.node import Node

from physreflect_ros.nodes.common import LATCHED_QOS, RELIABLE_QOS, Topics, advertise, stamp_now, subscribe


@dataclass
class EpisodeOutcome:
    """What the graph reported for one episode."""

    episode_id: int
    seed: int
    task: str
    success: bool = False
    reason: str = ""
    steps: int = 0
    stage_names: list[str] = field(default_factory=list)
    stages_done: list[bool] = field(default_factory=list)
    resamples: int = 0
    reflections: int = 0
    wall_s: float = 0.0
    disturbances: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {
            "episode_id": self.episode_id, "seed": self.seed, "task": self.task, "success": self.success,
            "reason": self.reason, "steps": self.steps,
            "stages": dict(zip(self.stage_names, self.stages_done, strict=False)),
            "resamples": self.resamples, "reflections": self.reflections, "wall_s": round(self.wall_s, 3),
            "disturbances": self.disturbances,
        }


START_RESEND_S = 1.0  # a START the driver has not answered is repeated this often
START_TIMEOUT_S = 60.0  # a START the driver neither starts nor answers within this is reported


class GraphTimeout(RuntimeError):
    """The graph did not do what was expected in time; the message says what was seen."""


class EpisodeClient(Node):
    """Starts episodes and waits for their end."""

    def __init__(self, node_name: str = "episode_client", run_token: str | None = None) -> None:
        super().__init__(node_name)
        from physreflect_ros.graph.protocol import new_token

        # this run's id (graph.protocol): our commands carry it, and only statuses that carry it are ours
        self.run_token = new_token() if run_token is None else run_token
        self.foreign_statuses = 0
        self.pub = advertise(self, EpisodeCommand, Topics.EPISODE_COMMAND, RELIABLE_QOS)
        self.status: dict[int, EpisodeStatus] = {}
        self.transitions: dict[int, int] = {}
        self.resamples: dict[int, int] = {}
        self.reflections: dict[int, int] = {}
        self.last_status: EpisodeStatus | None = None
        subscribe(self, EpisodeStatus, Topics.EPISODE_STATUS, self._on_status, LATCHED_QOS)
        subscribe(self, Transition, Topics.TRANSITION, self._on_transition, RELIABLE_QOS)

    def _on_status(self, msg: EpisodeStatus) -> None:
        self.last_status = msg
        if msg.run_token != self.run_token:
            self.foreign_statuses += 1  # another run's episode (or a forged status): never ours
            return
        self.status[msg.episode_id] = msg

    def _on_transition(self, msg: Transition) -> None:
        e = msg.episode_id
        self.transitions[e] = self.transitions.get(e, 0) + 1
        self.resamples[e] = self.resamples.get(e, 0) + max(0, msg.attempts - 1)
        self.reflections[e] = self.reflections.get(e, 0) + int(msg.reflection_triggered)

    def spin_until(self, predicate: Callable[[], bool], timeout_s: float, what: str,
                   alive: Callable[[], bool] | None = None) -> None:
        """Spin until predicate() or raise GraphTimeout naming `what` and what was seen."""
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                msg = f"timed out after {timeout_s:.0f} s waiting for {what}; last status: {self._seen()}"
                raise GraphTimeout(msg)
            if alive is not None and not alive():
                msg = f"the graph stopped while waiting for {what}; last status: {self._seen()}"
                raise GraphTimeout(msg)
            rclpy.spin_once(self, timeout_sec=0.05)

    def _seen(self) -> str:
        s = self.last_status
        if s is None:
            return "no EpisodeStatus received"
        from physreflect_ros.graph.protocol import who

        whose = "this run" if s.run_token == self.run_token else who(s.run_token)
        return (f"episode {s.episode_id} of {whose} event {s.event} step {s.step_id} stage {s.stage_index} "
                f"driver '{s.driver_state}' reason '{s.termination_reason}'")

    # what each node of the loop shows on the graph once it is up: (topic, role, who provides it)
    PEERS: tuple[tuple[str, str, str], ...] = (
        (Topics.EPISODE_COMMAND, "subscriber", "arm_driver (or trajectory_bridge)"),
        (Topics.EPISODE_STATUS, "publisher", "arm_driver (or trajectory_bridge)"),
        (Topics.STATE, "publisher", "perception_state"),
        (Topics.CANDIDATES, "publisher", "policy_sampler"),
        (Topics.ACTION, "publisher", "feasibility_scorer"),
        (Topics.TRANSITION, "publisher", "reflector"),
    )

    def missing_peers(self) -> list[str]:
        """The nodes of the loop not yet seen on the graph, each with the topic that shows it."""
        out = []
        for topic, role, who in self.PEERS:
            n = self.count_subscribers(topic) if role == "subscriber" else self.count_publishers(topic)
            if n < 1:
                out.append(f"{who} (no {role} on {topic})")
        if not out and self.pub.get_subscription_count() < 1:
            # the graph cache can list a reader before this process's writer matches it, and a START
            # published then is never delivered
            out.append(f"arm_driver (or trajectory_bridge) (seen, but our {Topics.EPISODE_COMMAND} writer has not "
                       "matched its reader yet)")
        return out

    def graph_ready(self) -> bool:
        """Every node of the loop is up: the driver and the recorder listen, the decision nodes publish,
        and our own command writer has matched the driver's reader."""
        return not self.missing_peers()

    def recorder_ready(self, name: str = "recorder") -> bool:
        """The recorder node subscribes to the loop's topics (checked by node name, so another
        listener such as a monitor cannot stand in for it)."""
        return all(
            any(info.node_name == name for info in self.get_subscriptions_info_by_topic(self.resolve_topic_name(t)))
            for t in (Topics.EPISODE_COMMAND, Topics.TRANSITION, Topics.ACTION)
        )

    def wait_for_graph(self, alive: Callable[[], bool] | None = None, timeout_s: float = 120.0,
                       settle_s: float = 1.0) -> None:
        """Wait until every node is up and the recorder subscribes, then let discovery between the
        other processes settle (they match each other a little after we see them)."""
        try:
            self.spin_until(self.graph_ready, timeout_s, "every node of the graph to come up", alive)
        except GraphTimeout as exc:
            msg = f"{exc}; missing: {', '.join(self.missing_peers()) or 'none (they came up just now)'}"
            raise GraphTimeout(msg) from None
        self.spin_until(self.recorder_ready, 30.0, "the recorder to subscribe", alive)
        end = time.monotonic() + settle_s
        self.spin_until(lambda: time.monotonic() > end, settle_s + 5.0, "discovery to settle", alive)

    def command(self, kind: int, episode_id: int, *, seed: int = 0, task: str = "", disturbances: str = "",
                max_steps: int = 0, preempt: bool = False) -> EpisodeCommand:
        """An EpisodeCommand of this run (published by the caller)."""
        cmd = EpisodeCommand()
        cmd.header.stamp = stamp_now(self)
        cmd.command, cmd.episode_id, cmd.seed = kind, episode_id, seed
        cmd.task, cmd.disturbances, cmd.max_steps = task, disturbances, max_steps
        cmd.run_token, cmd.preempt = self.run_token, preempt
        return cmd

    def stop_episode(self, episode_id: int) -> None:
        """Ask the driver to end this run's episode (its END status says 'aborted')."""
        self.pub.publish(self.command(EpisodeCommand.COMMAND_STOP, episode_id))

    def run_episode(self, episode_id: int, seed: int, *, task: str = "", disturbances: str = "",
                    max_steps: int = 0, timeout_s: float = 300.0, start_timeout_s: float = START_TIMEOUT_S,
                    preempt: bool = False, alive: Callable[[], bool] | None = None) -> EpisodeOutcome:
        """Start one episode and wait for its EVENT_END (an abort or preemption ends the wait at once,
        with the reason); GraphTimeout if the driver has not started it within start_timeout_s."""
        cmd = self.command(EpisodeCommand.COMMAND_START, episode_id, seed=seed, task=task,
                           disturbances=disturbances, max_steps=max_steps, preempt=preempt)
        t0 = time.monotonic()
        self.pub.publish(cmd)
        resend_at = t0 + START_RESEND_S

        def started() -> bool:
            nonlocal resend_at
            if episode_id in self.status:
                return True
            # DDS drops a sample that reaches a reader before it has matched the writer (a volatile
            # reader takes nothing from before), so the START is repeated until the driver answers;
            # the driver ignores a repeat of the START it obeyed (graph.protocol)
            if time.monotonic() >= resend_at:
                self.pub.publish(cmd)
                resend_at = time.monotonic() + START_RESEND_S
            return False

        # a refused START (another run's episode is running) would otherwise be waited out in silence
        self.spin_until(started, start_timeout_s,
                        f"the driver to start episode {episode_id} (a START is refused while another run's "
                        "episode runs, unless it preempts: see the driver's log)", alive)

        def driver_restarted() -> bool:
            # a driver that starts publishes its idle status (episode 0): ours is gone with its old process
            d = self.last_status
            return d is not None and d.episode_id == 0 and d.driver_state == "idle" and d.run_token != self.run_token

        def ended() -> bool:
            s = self.status.get(episode_id)
            return (s is not None and s.event == EpisodeStatus.EVENT_END and s.done) or driver_restarted()
        self.last_status = self.status[episode_id]
        self.spin_until(ended, timeout_s, f"the end of episode {episode_id} (seed {seed})", alive)
        if driver_restarted() and not self.status[episode_id].done:
            return self._outcome(episode_id, seed, t0, lost="error: the arm driver restarted during the episode "
                                 "(it reports idle); the episode is lost")
        # the last Transition may trail the END status by a hop: give it a moment
        steps = self.status[episode_id].step_id
        try:
            self.spin_until(lambda: self.transitions.get(episode_id, 0) >= steps, 5.0,
                            f"{steps} transitions of episode {episode_id}", alive)
        except GraphTimeout as exc:
            self.get_logger().warning(str(exc))
        return self._outcome(episode_id, seed, t0)

    def _outcome(self, episode_id: int, seed: int, t0: float, lost: str = "") -> EpisodeOutcome:
        """The outcome from the episode's last status; `lost`: the episode never ended, and why."""
        s = self.status[episode_id]
        return EpisodeOutcome(
            episode_id, seed, s.task, bool(s.success) and not lost, lost or s.termination_reason, int(s.step_id),
            list(s.stage_names), [bool(x) for x in s.stages_done], self.resamples.get(episode_id, 0),
            self.reflections.get(episode_id, 0), time.monotonic() - t0, list(s.disturbances_fired),
        )
