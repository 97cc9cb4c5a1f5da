"""The graph of separate processes over real DDS on loopback: episodes, bags, kills, malformed input."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy

from physreflect_ros.bag.plain import from_rosbags, plain_equal, to_rosbags
from physreflect_ros.bag.reader import is_finalized, iter_messages, read_metadata
from physreflect_ros.bag.repair import repair_bag
from physreflect_ros.bag.typestore import typestore
from physreflect_ros.graph.launcher import Launcher
from physreflect_ros.graph.specs import graph_specs
from physreflect_ros.nodes.episode_client import EpisodeClient
from physreflect_ros.rosenv import pick_domain_id

pytestmark = pytest.mark.graph
STORE = typestore()
HERE = Path(__file__).resolve().parent
TRANSITION = "physreflect_msgs/msg/Transition"


def _domain(k: int) -> int:
    return pick_domain_id(os.getpid() + 17 * k)


def _decode(bag: Path, topic: str) -> list[dict]:
    out = []
    for m in iter_messages(bag, topics=[topic]):
        out.append(from_rosbags(STORE.deserialize_cdr(m.data, m.typename), STORE))
    return out


def _in_process(models: Path, variant: str, task: str, seed: int, max_steps: int, episode_id: int = 1,
                perception: str = "privileged") -> list[dict]:
    from physreflect_ros.core.controller import ExecutionConfig
    from physreflect_ros.graph.episode import run_episode
    from physreflect_ros.graph.factory import load_controller

    ctrl = load_controller(models, ExecutionConfig(variant=variant))
    recs: list[dict] = []
    run_episode(task, seed, controller=ctrl, episode_id=episode_id, max_steps=max_steps,
                sink=lambda _t, _ty, p, _s: recs.append(p), perception=perception)
    # through the same CDR as the bag, so float32 fields compare exactly
    return [from_rosbags(STORE.deserialize_cdr(STORE.serialize_cdr(to_rosbags(r, TRANSITION, STORE), TRANSITION),
                                               TRANSITION), STORE) for r in recs]


def _assert_same_transitions(graph: list[dict], inproc: list[dict]) -> None:
    assert len(graph) == len(inproc), f"graph recorded {len(graph)} transitions, in-process {len(inproc)}"
    for g, i in zip(graph, inproc, strict=True):
        for key, value in g.items():
            if key == "header":
                continue
            other = i[key]
            if isinstance(value, float) and math.isnan(value):
                assert math.isnan(other), (g["step_id"], key, value, other)
                continue
            assert plain_equal(value, other), f"step {g['step_id']}: {key} differs: graph {value!r} vs {other!r}"


@pytest.mark.parametrize("variant", ["full", "no_reflection"])
def test_run_records_every_step_and_equals_the_in_process_runner(tiny_models: Path, tmp_path: Path,
                                                                  ros_environ: dict[str, str], variant: str) -> None:
    from physreflect_ros.graph.episode import episode_seed

    bag = tmp_path / "run1"
    exe = Path(sys.executable).with_name("physreflect")
    proc = subprocess.run(
        [str(exe), "run", "--models", str(tiny_models), "--task", "drawer_cycle", "--variant", variant,
         "--episodes", "1", "--seed", "3", "--max-steps", "25", "--bag", str(bag), "--json",
         "--domain-id", str(_domain(1 if variant == "full" else 5))],
        env=ros_environ, capture_output=True, text=True, timeout=240, check=False,
    )
    assert proc.returncode == 0, f"run exited {proc.returncode}\nstderr:\n{proc.stderr[-3000:]}"
    summary = json.loads(proc.stdout)
    assert len(summary["episodes"]) == 1 and summary["episodes"][0]["steps"] == 25
    assert is_finalized(bag)
    # 0 messages lost on every topic, by the publishers' own sequence numbers
    meta = read_metadata(bag)
    assert meta is not None
    counts = json.loads(meta["custom_data"]["physreflect.topic_counts"])
    lost = {t: c["lost"] for t, c in counts.items() if c["lost"]}
    assert not lost, f"messages lost: {lost}"
    # per decision step: K candidates with K energies, one ActionSegment, one Transition
    cands = _decode(bag, "/physreflect/candidates")
    energy = _decode(bag, "/physreflect/energy")
    actions = _decode(bag, "/physreflect/action_segment")
    trans = _decode(bag, "/physreflect/transition")
    steps = list(range(25))
    assert [t["step_id"] for t in trans] == steps
    assert [a["step_id"] for a in actions] == steps
    for c in cands:
        assert c["k"] >= 1 and c["actions"].size == c["k"] * c["horizon"] * 7
    assert {c["step_id"] for c in cands} == set(steps)
    by_key = {(e["step_id"], e["attempt"]): e for e in energy}
    for c in cands:
        e = by_key[(c["step_id"], c["attempt"])]
        assert e["energies"].size == c["k"], (c["step_id"], c["attempt"])
    # an independent reader decodes the same bag
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with next(bag.glob("*.mcap")).open("rb") as f:
        n = sum(1 for _ in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=["/physreflect/transition"]))
    assert n == 25
    # and the graph produced exactly what the in-process runner produces for the same seed
    _assert_same_transitions(trans, _in_process(tiny_models, variant, "drawer_cycle",
                                                episode_seed(3, "drawer_cycle", 0), 25))


class _Graph:
    """Launcher + client in this process, for tests that kill nodes."""

    def __init__(self, models: Path, tmp: Path, domain: int, on_death: str = "ignore", **overrides: dict) -> None:
        self.bag = tmp / "bag"
        specs = graph_specs(task="drawer_cycle", variant="full", models_dir=models, bag_path=self.bag,
                            overrides=overrides)
        self.launcher = Launcher(specs, log_dir=tmp / "logs", domain_id=domain, on_death=on_death)
        self.domain = domain

    def __enter__(self) -> _Graph:
        self.launcher.start()
        rclpy.init(domain_id=self.domain)
        self.client = EpisodeClient("test_client")
        self.client.wait_for_graph(self.launcher.poll)
        return self

    def pid(self, name: str) -> int:
        node = next(n for n in self.launcher.nodes if n.spec.name == name)
        assert node.proc is not None
        return node.proc.pid

    def log(self, name: str) -> str:
        return (self.launcher.log_dir / f"{name}.log").read_text()

    def __exit__(self, *exc: object) -> None:
        # the graph first (SIGINT, then SIGKILL after its bound): a node spinning in Fast DDS after a
        # peer was SIGKILLed then cannot hold up this process's own DDS shutdown (docs/experiments.md)
        self.launcher.stop()
        self.client.destroy_node()
        rclpy.try_shutdown()


def _start(client: EpisodeClient, episode: int, seed: int, max_steps: int) -> None:
    from physreflect_msgs.msg import EpisodeCommand

    client.pub.publish(client.command(EpisodeCommand.COMMAND_START, episode, seed=seed, max_steps=max_steps))


def test_kill_9_recorder_then_repair_recovers_all_but_the_last_second(tiny_models: Path, tmp_path: Path) -> None:
    with _Graph(tiny_models, tmp_path, _domain(2)) as g:
        received: list[tuple[float, int]] = []
        from physreflect_msgs.msg import Transition

        g.client.create_subscription(Transition, "physreflect/transition",
                                     lambda m: received.append((time.time(), m.step_id)), 50)
        _start(g.client, 1, 11, 0)
        # well into the episode (the graph runs tens of steps a second): 2 s after the first transition
        g.client.spin_until(lambda: bool(received) and time.time() - received[0][0] >= 2.0, 60,
                            "2 s of transitions", g.launcher.poll)
        os.kill(g.pid("recorder"), signal.SIGKILL)
        killed_at = time.time()
        g.client.spin_until(lambda: not g.launcher.nodes[0].alive, 10, "the recorder to die")
        assert g.launcher.poll() is True  # on_death=ignore: the graph goes on
        assert any("recorder" in d and "-9" in d for d in g.launcher.deaths), g.launcher.deaths
    assert not is_finalized(g.bag)
    report = repair_bag(g.bag)
    assert is_finalized(g.bag), report.summary()
    recovered = {t["step_id"] for t in _decode(g.bag, "/physreflect/transition")}
    due = {step for t, step in received if t <= killed_at - 1.0}
    assert due and due <= recovered, f"missing after repair: {sorted(due - recovered)[:10]}"


def test_kill_policy_node_driver_holds_within_watchdog_and_launcher_reports(tiny_models: Path, tmp_path: Path) -> None:
    watchdog = 0.5
    with _Graph(tiny_models, tmp_path, _domain(3), arm_driver={"watchdog_timeout_s": watchdog}) as g:
        _start(g.client, 1, 12, 0)
        g.client.spin_until(lambda: g.client.transitions.get(1, 0) >= 20, 60, "20 transitions", g.launcher.poll)
        os.kill(g.pid("policy_sampler"), signal.SIGKILL)
        killed = time.monotonic()

        def holding() -> bool:
            s = g.client.status.get(1)
            return s is not None and s.driver_state.startswith("holding")
        g.client.spin_until(holding, watchdog + 3.0, "the driver to hold position")
        held_after = time.monotonic() - killed
        assert g.client.status[1].variant == "full"  # the driver says which variant runs
        g.launcher.poll()
        deaths = list(g.launcher.deaths)
    assert held_after <= watchdog + 1.5, f"driver held after {held_after:.2f} s (watchdog {watchdog} s)"
    assert any("policy_sampler" in d and "exit code -9" in d for d in deaths), deaths


def test_malformed_inputs_are_rejected_and_the_run_continues(tiny_models: Path, tmp_path: Path,
                                                             ros_environ: dict[str, str]) -> None:
    from physreflect_ros.graph.episode import episode_seed

    seed = episode_seed(5, "drawer_cycle", 0)
    with _Graph(tiny_models, tmp_path, _domain(4)) as g:
        env = dict(ros_environ, ROS_DOMAIN_ID=str(g.domain))
        bad = subprocess.Popen([sys.executable, str(HERE / "bad_publisher.py"), "1", "2.5"], env=env,
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert bad.stdout is not None
        assert bad.stdout.readline().strip() == "ready"
        _start(g.client, 1, seed, 120)  # malformed traffic arrives throughout the episode
        g.client.spin_until(lambda: 1 in g.client.status and g.client.status[1].done, 120, "episode 1 to end",
                            g.launcher.poll)
        _out, err = bad.communicate(input="", timeout=60)  # closing its stdin ends the flood
        assert bad.returncode == 0, err
        assert all(n.alive for n in g.launcher.nodes), g.launcher.status()
        logs = {n: g.log(n) for n in ("arm_driver", "feasibility_scorer", "perception_state", "reflector")}
        end = time.monotonic() + 1.0
        g.client.spin_until(lambda: time.monotonic() > end, 5, "the last messages")
    assert "rejected action_segment" in logs["arm_driver"]
    for reason in ("NaN", "out of range", "unknown episode id", "expected horizon*7"):
        assert reason in logs["arm_driver"], reason
    # the stray STARTs of a task that does not exist: refused as such when idle, by the protocol meanwhile
    assert "cannot start episode" in logs["arm_driver"] or "from an anonymous sender refused" in logs["arm_driver"]
    assert "rejected candidate set" in logs["feasibility_scorer"]
    assert "do not match" in logs["feasibility_scorer"] and "NaN" in logs["feasibility_scorer"]
    assert "rejected observation" in logs["perception_state"]
    assert "rejected action segment" in logs["reflector"]
    # the malformed traffic changed nothing: the episode is the one the in-process runner produces
    _assert_same_transitions(_decode(g.bag, "/physreflect/transition") if is_finalized(g.bag) else [],
                             _in_process(tiny_models, "full", "drawer_cycle", seed, 120))
    assert np.isfinite([t["energy"] for t in _decode(g.bag, "/physreflect/transition")]).all()


def test_a_stray_client_cannot_derail_a_run_and_a_preemption_ends_its_wait_at_once(tiny_models: Path,
                                                                                      tmp_path: Path) -> None:
    from physreflect_msgs.msg import EpisodeCommand, EpisodeStatus

    from physreflect_ros.nodes.common import LATCHED_QOS, Topics

    with _Graph(tiny_models, tmp_path, _domain(6)) as g:
        stray = EpisodeClient("stray_client")  # another run on the same domain, with its own token
        forge = stray.create_publisher(EpisodeStatus, Topics.EPISODE_STATUS, LATCHED_QOS)
        g.client.spin_until(lambda: stray.pub.get_subscription_count() >= 1 and forge.get_subscription_count() >= 1,
                            30, "the stray client to match", g.launcher.poll)
        done: dict[str, float] = {}

        def meddle() -> bool:
            # called on every spin of the run's wait: once the episode is under way, do what a stray would
            if "stray" not in done and g.client.transitions.get(1, 0) >= 10:
                stray.pub.publish(stray.command(EpisodeCommand.COMMAND_START, 1, seed=99))  # same id, no preempt
                stray.pub.publish(stray.command(EpisodeCommand.COMMAND_STOP, 1))
                for token in (stray.run_token, ""):  # forged ENDs of episode 1, under other runs' tokens
                    forge.publish(EpisodeStatus(episode_id=1, event=EpisodeStatus.EVENT_END, done=True,
                                                termination_reason="forged", run_token=token))
                done["stray"] = time.monotonic()
            return g.launcher.poll()

        o1 = g.client.run_episode(1, 12, max_steps=60, alive=meddle)
        assert "stray" in done and o1.reason in ("timeout", "success") and o1.reason != "forged"
        assert o1.steps == 60 or o1.success
        assert g.client.foreign_statuses >= 2

        def preempt() -> bool:
            if "preempt" not in done and g.client.transitions.get(2, 0) >= 5:
                stray.pub.publish(stray.command(EpisodeCommand.COMMAND_START, 7, seed=5, max_steps=5, preempt=True))
                done["preempt"] = time.monotonic()
            return g.launcher.poll()

        o2 = g.client.run_episode(2, 13, max_steps=0, alive=preempt)
        waited = time.monotonic() - done["preempt"]
        assert o2.reason.startswith("preempted by episode 7 of run ") and waited < 5.0, (o2.reason, waited)
        stray.destroy_node()
    log = g.log("arm_driver")  # after the graph stopped: every line is in the file
    assert "START of episode 1 from run" in log and "refused: episode 1 of run" in log
    assert "STOP of episode 1 from run" in log and "refused" in log
    assert "preempted by episode 7" in log


@pytest.mark.parametrize("victim", ["policy_sampler", "reflector", "perception_state", "feasibility_scorer"])
def test_a_node_restarted_mid_episode_rejoins_it_or_the_episode_ends_with_a_reason(tiny_models: Path, tmp_path: Path,
                                                                                   victim: str) -> None:
    with _Graph(tiny_models, tmp_path, _domain(7), on_death="restart") as g:
        _start(g.client, 1, 21, 0)
        g.client.spin_until(lambda: g.client.transitions.get(1, 0) >= 15, 60, "15 transitions", g.launcher.poll)
        os.kill(g.pid(victim), signal.SIGKILL)
        before = g.client.transitions.get(1, 0)

        def resumed_or_ended() -> bool:
            s = g.client.status.get(1)
            return (s is not None and s.done) or g.client.transitions.get(1, 0) >= before + 10

        t0 = time.monotonic()
        g.client.spin_until(resumed_or_ended, 90, f"the episode to go on or end after {victim} restarted",
                            g.launcher.poll)
        bound = time.monotonic() - t0
        s = g.client.status.get(1)
        restarts = list(g.launcher.deaths)
    assert any(victim in d for d in restarts), restarts
    if s is not None and s.done:
        assert s.termination_reason, "an episode that ends after a restart says why"
    assert bound < 90, bound


def test_a_driver_restart_ends_the_clients_wait_with_the_reason(tiny_models: Path, tmp_path: Path) -> None:
    # the episode dies with the simulator's process: the client is told at once, not after its timeout
    with _Graph(tiny_models, tmp_path, _domain(8), on_death="restart") as g:
        killed: dict[str, float] = {}

        def kill_once() -> bool:
            if not killed and g.client.transitions.get(1, 0) >= 15:
                os.kill(g.pid("arm_driver"), signal.SIGKILL)
                killed["at"] = time.monotonic()
            return g.launcher.poll()

        o = g.client.run_episode(1, 21, max_steps=0, timeout_s=120, alive=kill_once)
        waited = time.monotonic() - killed["at"]
    assert o.reason.startswith("error: the arm driver restarted during the episode"), o.reason
    assert waited < 60 and not o.success


def test_a_hold_that_nothing_ends_ends_the_episode_with_a_named_error(tiny_models: Path, tmp_path: Path) -> None:
    with _Graph(tiny_models, tmp_path, _domain(9), arm_driver={"hold_timeout_s": 3.0}) as g:  # on_death ignore
        killed: dict[str, float] = {}

        def kill_once() -> bool:
            if not killed and g.client.transitions.get(1, 0) >= 10:
                os.kill(g.pid("policy_sampler"), signal.SIGKILL)  # not restarted: nothing will command the arm
                killed["at"] = time.monotonic()
            return g.launcher.poll()

        o = g.client.run_episode(1, 21, max_steps=0, timeout_s=120, alive=kill_once)
        waited = time.monotonic() - killed["at"]
    assert o.reason.startswith("error: no valid command for"), o.reason
    # the driver's 3 s run from the last command it got, which the sampler sent a moment before the
    # kill (this test sees a transition only after it was published): a little under 3 s from the kill
    assert "hold_timeout_s 3" in o.reason and 2.0 <= waited < 15.0, waited
