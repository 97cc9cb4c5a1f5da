"""What the two nodes in front of the arm share (arm_driver, trajectory_bridge).

Both take physreflect/action_segment for an episode they run (or, the bridge with episode_manager
external, follow) and report it in EpisodeStatus: they keep the same episode bookkeeping, check a
segment against it the same way, count resamples and reflections from the commands themselves and
fill the same EpisodeStatus fields, and bound a hold the same way (HOLD_PARAMS, hold_step).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np
from physreflect_msgs.msg import ActionSegment, EpisodeCommand, EpisodeStatus

from physreflect_ros.graph.protocol import Verdict, judge_start, judge_stop, who
from physreflect_ros.nodes.common import ManagedNode, Param, RejectLog, stamp_now
from physreflect_ros.robot.segments import check_segment

# declared by both nodes: a hold re-sends the step's observation and ends the episode after a bound
# a START repeated this long after its episode started (or while it runs) is the same START again
REPEAT_WINDOW_S = 30.0
HOLD_PARAMS = (
    Param("resend_s", 2.0, "while holding, re-send the step's observation this often, so a node that restarted "
          "or joined late gets the step it missed (s, 0 = never)", low=0.0, high=60.0),
    Param("hold_timeout_s", 60.0, "end the episode with a named error after holding this long (s, 0 = never)",
          low=0.0, high=3600.0),
)


class ArmEpisodeNode(ManagedNode):
    """Shared part of arm_driver and trajectory_bridge: the episode, segment checks, counters, status."""

    def __init__(self, node_name: str, params: Sequence[Param]) -> None:
        super().__init__(node_name, params)
        self.rejects = RejectLog(self)
        self.episode_id: int | None = None
        self.active = False
        self.expected_step = 0
        self.seed = 0
        self.task = str(self.params["task"])
        self.holding = ""
        self.last_command = time.monotonic()
        self.run_token = ""  # EpisodeCommand.run_token of the running episode's run (graph.protocol)
        # the episode last started, (id, run token, when): a repeat of its START is ignored
        self.last_started: tuple[int, str, float] | None = None
        self._last_resend = 0.0
        self.resent = 0
        self.reset_counts()

    def reset_counts(self) -> None:
        """Zero the resample and reflection counters (a new episode)."""
        self.resample_count = 0
        self.reflection_count = 0
        self._last_token = ""

    def judge(self, msg: EpisodeCommand) -> Verdict:
        """What to do with an EpisodeCommand under the episode protocol (graph.protocol); a refusal is
        counted and logged here, a preemption logged with who preempted."""
        running = (int(self.episode_id or 0), self.run_token) if self.active else None
        if msg.command == EpisodeCommand.COMMAND_STOP:
            v = judge_stop(running, int(msg.episode_id), msg.run_token)
        elif msg.command == EpisodeCommand.COMMAND_START:
            last = self.last_started
            recent = None
            if last is not None and (self.active or time.monotonic() - last[2] < REPEAT_WINDOW_S):
                recent = (last[0], last[1])
            v = judge_start(running, int(msg.episode_id), msg.run_token, bool(msg.preempt), recent)
        else:
            v = Verdict("refuse", f"unknown command {msg.command}")
        if v.action == "refuse":
            self.rejects("episode_command", v.reason)
        elif v.action == "ignore" and msg.command == EpisodeCommand.COMMAND_START:
            self.get_logger().debug(v.reason)
        elif v.action == "preempt":
            self.get_logger().warning(f"episode {self.episode_id} of {who(self.run_token)} {v.reason}")
        return v

    def check_command(self, msg: ActionSegment, running: bool) -> tuple[np.ndarray | None, str]:
        """(the segment's actions, "") or (None, why not) for an episode that is `running`."""
        # the message itself first (so a malformed command is named for what is wrong with it),
        # then whether it applies to the running episode and the step the node waits for
        acts, why = check_segment(np.asarray(msg.actions), msg.horizon, msg.action_dim, msg.execute_steps)
        if acts is None:
            return None, why
        if not running:
            return None, f"no episode is running (command for episode {msg.episode_id})"
        if msg.episode_id != self.episode_id:
            return None, f"unknown episode id {msg.episode_id} (running {self.episode_id})"
        if msg.step_id != self.expected_step:
            return None, f"step id {msg.step_id} is not the expected {self.expected_step}"
        return acts, ""

    def accept_command(self, msg: ActionSegment, what: str) -> None:
        """A segment goes to the arm: it feeds the watchdog, is counted and ends a hold (logged as `what`)."""
        self.last_command = time.monotonic()
        # counted from the commands themselves (subscribing to Transition for this cost the driver
        # a third of its CPU): resamples behind each segment, and guidance tokens as they take effect
        self.resample_count += max(0, int(msg.attempts) - 1)
        if msg.guidance_token and msg.guidance_token != self._last_token:
            self.reflection_count += 1
        self._last_token = msg.guidance_token
        if self.holding:
            self.get_logger().info(f"{what} resumed: leaving hold")
            self.holding = ""

    def hold_step(self, idle: float, resend: Callable[[], None]) -> str:
        """While holding `idle` s: the END reason once hold_timeout_s has passed, else "" after calling
        `resend` (re-publish the step's observation) every resend_s."""
        # a restarted or late node missed the step's observation; perception_state answers a repeat
        # with the same state, so a re-send is harmless to a node that already has it
        limit = float(self.params["hold_timeout_s"])
        if limit and idle > limit:
            self.get_logger().error(f"episode {self.episode_id}: no valid command for {idle:.0f} s; ending it")
            return (f"error: no valid command for {idle:.0f} s (hold_timeout_s {limit:g}): a node of the loop is "
                    "down or lost a message; see the launcher's log and /diagnostics")
        every = float(self.params["resend_s"])
        now = time.monotonic()
        if every and now - self._last_resend >= every:
            self._last_resend = now
            self.resent += 1
            self.get_logger().info(f"holding at step {self.expected_step}: re-sending its observation",
                                   throttle_duration_sec=10.0)
            resend()
        return ""

    def new_status(self, event: int, reason: str = "") -> EpisodeStatus:
        """An EpisodeStatus with the episode, step, state and counters filled in (the caller adds the
        stages, instruction and success it knows, and publishes it)."""
        s = EpisodeStatus()
        s.header.stamp = stamp_now(self)
        s.episode_id, s.event, s.seed, s.task = self.episode_id or 0, event, self.seed, self.task
        s.variant = str(self.params.get("variant", ""))
        s.run_token = self.run_token
        s.step_id = self.expected_step
        s.done = not self.active
        s.termination_reason = reason
        s.driver_state = self.holding or ("running" if self.active else "idle")
        s.resample_count, s.reflection_count = self.resample_count, self.reflection_count
        return s
