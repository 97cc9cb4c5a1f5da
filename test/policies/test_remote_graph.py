"""`physreflect run --policy openvla` end to end: the graph of processes over DDS against a fake OpenVLA
server on loopback, with the arm driver's camera feeding the sampler; the bag holds every step.

The server's first two replies are bad ("error", then a NaN action): nothing may be published for
them, the driver holds position, and the sampler's retry carries the episode on once the server
answers well."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fake_policy_server import FakePolicyServer

from physreflect_ros.bag.plain import from_rosbags
from physreflect_ros.bag.reader import is_finalized, iter_messages
from physreflect_ros.bag.typestore import typestore
from physreflect_ros.policies.remote.actions import COMMAND_HIGH, COMMAND_LOW
from physreflect_ros.rosenv import pick_domain_id

pytestmark = pytest.mark.graph
STORE = typestore()
STEPS = 5
# a scripted move: 1 cm along +x, 0.5 cm down, gripper open (OpenVLA: 1 = open)
SCRIPTED = (0.01, 0.0, -0.005, 0.0, 0.0, 0.0, 1.0)


def _decode(bag: Path, topic: str) -> list[dict]:
    return [from_rosbags(STORE.deserialize_cdr(m.data, m.typename), STORE) for m in iter_messages(bag, topics=[topic])]


def test_run_with_an_openvla_server_records_every_step(tiny_models: Path, tmp_path: Path,
                                                       ros_environ: dict[str, str]) -> None:
    bag = tmp_path / "vla"
    exe = Path(sys.executable).with_name("physreflect")
    with FakePolicyServer("openvla", action=SCRIPTED, script=["error", "nan"]) as srv:
        proc = subprocess.run(
            [str(exe), "run", "--models", str(tiny_models), "--task", "drawer_cycle", "--variant", "no_reflection",
             "--episodes", "1", "--seed", "4", "--max-steps", str(STEPS), "--bag", str(bag), "--json",
             "--episode-timeout", "60", "--domain-id", str(pick_domain_id(os.getpid() + 211)),
             "--policy", "openvla", "--policy-url", srv.url, "--camera-rate", "10"],
            env=ros_environ, capture_output=True, text=True, timeout=150, check=False,
        )
        requests = list(srv.requests)
    logs = bag.with_name(bag.name + ".logs")
    sampler_log = (logs / "policy_sampler.log").read_text() if (logs / "policy_sampler.log").is_file() else ""
    assert proc.returncode == 0, f"run exited {proc.returncode}\nstderr:\n{proc.stderr[-3000:]}\n{sampler_log[-2000:]}"
    summary = json.loads(proc.stdout)
    assert summary["episodes"][0]["steps"] == STEPS, summary
    assert is_finalized(bag)
    trans = _decode(bag, "/physreflect/transition")
    assert [t["step_id"] for t in trans] == list(range(STEPS))
    # the server saw the rendered scene: the two bad replies, then one request per step (resamples
    # reuse the greedy reply)
    assert STEPS + 2 <= len(requests) <= 2 + 2 * STEPS, len(requests)
    for r in requests:
        assert r["image"].shape == (256, 256, 3) and r["image"].dtype == np.uint8 and r["image"].std() > 1.0
        assert r["instruction"]
    # every candidate set came from the server: nominal first, our gripper convention, driver bounds
    cands = _decode(bag, "/physreflect/candidates")
    assert cands and {c["policy_backend"] for c in cands} == {"openvla"}
    for c in cands:
        a = c["actions"].reshape(c["k"], c["horizon"], 7)
        np.testing.assert_allclose(a[0, 0], [0.01, 0.0, -0.005, 0.0, 0.0, 0.0, 0.0], atol=1e-6)
        assert np.all(a >= COMMAND_LOW) and np.all(a <= COMMAND_HIGH)
        assert c["latency_ms"] > 0
    # and what the arm executed is one of them: moving +x, gripper open
    for seg in _decode(bag, "/physreflect/action_segment"):
        first = seg["actions"].reshape(-1, 7)[0]
        assert 0.0 < first[0] < 0.03 and first[6] == 0.0, first
    # the bad replies were reported and published nothing; the driver held meanwhile
    assert "answered 'error'" in sampler_log and "NaN" in sampler_log, sampler_log[-2000:]
    assert "holding: no valid command" in (logs / "arm_driver.log").read_text()
