"""The episode protocol's rules (no rclpy): who may start, stop or preempt the running episode.

Every EpisodeCommand names its run (run_token, a random id per client run; "" for an anonymous
sender such as `ros2 topic pub`), and every EpisodeStatus carries the token of the run whose
episode it reports, so a client listens only to its own episodes. A START while an episode runs
is refused unless it says preempt (then the running episode ends first, with the preempting run
named as the reason); a repeat of the START just obeyed is ignored (clients repeat a START until
the driver answers); a STOP is obeyed only from the run that owns the episode.

What this protects against: mistakes and a second client on the same domain (a stray
`physreflect run`, a test, a replayed command). What it does not: a hostile process on the
domain, which can read the tokens off the topics (DDS without SROS2 has no authentication; keep
it on loopback, as every script here does).
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass


def new_token() -> str:
    """A run token: 16 random hex digits."""
    return secrets.token_hex(8)


def who(token: str) -> str:
    """How a log line names a run."""
    return f"run {token[:8]}" if token else "an anonymous sender"


@dataclass(frozen=True)
class Verdict:
    """What the driver does with a command: start, preempt (end the running one, then start), stop,
    refuse (named, counted) or ignore (nothing to do)."""

    action: str
    reason: str = ""


def judge_start(running: tuple[int, str] | None, episode_id: int, token: str, preempt: bool,
                recent: tuple[int, str] | None = None) -> Verdict:
    """A START for episode_id from run `token`; running: (episode id, owner's token), or None when idle;
    recent: the episode last started (id, token) while it runs or shortly after it started.

    A client repeats its START until the driver answers (DDS drops a sample sent before the reader
    matched the writer), so a repeat of the episode just started is ignored, not refused nor rerun.
    """
    if recent is not None and (episode_id, token) == recent:
        return Verdict("ignore", f"a repeated START of episode {episode_id} of {who(token)}, which started already")
    if running is None:
        return Verdict("start")
    running_id, owner = running
    if token == owner and episode_id == running_id:
        return Verdict("refuse", f"episode {episode_id} of {who(token)} is running already (a repeated START)")
    if not preempt:
        return Verdict("refuse", f"START of episode {episode_id} from {who(token)} refused: episode {running_id} of "
                                 f"{who(owner)} is running (a START that should end it sets preempt)")
    return Verdict("preempt", f"preempted by episode {episode_id} of {who(token)}")


def judge_stop(running: tuple[int, str] | None, episode_id: int, token: str) -> Verdict:
    """A STOP for episode_id from run `token`; running as for judge_start."""
    if running is None or episode_id != running[0]:
        return Verdict("ignore", f"STOP of episode {episode_id}, which is not running")
    owner = running[1]
    if token != owner:
        return Verdict("refuse", f"STOP of episode {episode_id} from {who(token)} refused: the episode belongs to "
                                 f"{who(owner)}")
    return Verdict("stop", "aborted")
