"""DDS environment for every process we start: discovery stays on loopback, one domain per run.

Without ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, DDS multicasts discovery on the machine's network
interfaces; with it, discovery is unicast on 127.0.0.1 and nothing leaves loopback. A distinct
ROS_DOMAIN_ID per run keeps parallel runs (tests, CI, a user's second terminal) from cross-talking.
Our Fast DDS profile (fastdds_loopback.xml, which says why) sends user data over UDP on 127.0.0.1
instead of Fast DDS's shared-memory transport, whose start-up livelock hung graphs here.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, MutableMapping

DISCOVERY_VAR = "ROS_AUTOMATIC_DISCOVERY_RANGE"
DOMAIN_VAR = "ROS_DOMAIN_ID"
PROFILE_VAR = "FASTRTPS_DEFAULT_PROFILES_FILE"
PEERS_VAR = "ROS_STATIC_PEERS"
LOOPBACK_PROFILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fastdds_loopback.xml")
# Fast DDS maps domain ids to UDP ports 7400 + 250*id; above 101 the ports collide with the
# ephemeral range on Linux, so ROS 2 documents 0..101 as the safe range.
MAX_DOMAIN_ID = 101
# Domains we hand out automatically; 0 (the ROS default) is left to the user's own graph.
AUTO_DOMAIN_RANGE = range(10, 100)


class RosEnvError(ValueError):
    """A DDS environment variable has a value we cannot use."""


def pick_domain_id(seed: int | None = None) -> int:
    """Choose a domain id for this run from AUTO_DOMAIN_RANGE, derived from the PID unless seeded."""
    base = os.getpid() if seed is None else seed
    return AUTO_DOMAIN_RANGE.start + base % len(AUTO_DOMAIN_RANGE)


def parse_domain_id(value: str | int) -> int:
    """Validate a ROS_DOMAIN_ID value, raising with the bad value in the message."""
    try:
        domain = int(value)
    except (TypeError, ValueError):
        msg = f"{DOMAIN_VAR} must be an integer in 0..{MAX_DOMAIN_ID}, got {value!r}"
        raise RosEnvError(msg) from None
    if not 0 <= domain <= MAX_DOMAIN_ID:
        msg = f"{DOMAIN_VAR} must be in 0..{MAX_DOMAIN_ID}, got {domain}"
        raise RosEnvError(msg)
    return domain


def ros_env(
    domain_id: int | None = None, base: Mapping[str, str] | None = None
) -> dict[str, str]:
    """Return a copy of `base` (default os.environ) with loopback-only discovery and a domain id.

    An explicit `domain_id` wins; else an existing ROS_DOMAIN_ID is kept; else one is picked. A Fast
    DDS profile the user set is kept; else ours (user data over UDP on 127.0.0.1) is set, except
    with ROS_STATIC_PEERS: a peer on another host could not reach a locator on 127.0.0.1.
    """
    env = dict(os.environ if base is None else base)
    env[DISCOVERY_VAR] = "LOCALHOST"
    if env.get(PEERS_VAR, "").strip():
        if env.get(PROFILE_VAR) == LOOPBACK_PROFILE:
            env.pop(PROFILE_VAR)
    elif not env.get(PROFILE_VAR):
        env[PROFILE_VAR] = LOOPBACK_PROFILE
    # ROS_LOCALHOST_ONLY is deprecated in Jazzy and conflicts with the range variable when both are set
    env.pop("ROS_LOCALHOST_ONLY", None)
    if domain_id is not None:
        env[DOMAIN_VAR] = str(parse_domain_id(domain_id))
    elif DOMAIN_VAR in env and env[DOMAIN_VAR] != "":
        env[DOMAIN_VAR] = str(parse_domain_id(env[DOMAIN_VAR]))
    else:
        env[DOMAIN_VAR] = str(pick_domain_id())
    return env


def apply_ros_env(
    domain_id: int | None = None, environ: MutableMapping[str, str] | None = None
) -> int:
    """Set the DDS variables in this process's environment (before rclpy.init) and return the domain id."""
    target = os.environ if environ is None else environ
    env = ros_env(domain_id, base=dict(target))
    target.pop("ROS_LOCALHOST_ONLY", None)
    target[DISCOVERY_VAR] = env[DISCOVERY_VAR]
    target[DOMAIN_VAR] = env[DOMAIN_VAR]
    if PROFILE_VAR in env:
        target[PROFILE_VAR] = env[PROFILE_VAR]
    else:
        target.pop(PROFILE_VAR, None)
    return int(env[DOMAIN_VAR])
