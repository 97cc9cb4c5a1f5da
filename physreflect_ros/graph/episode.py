"""The in-process runner: one episode on the simulated arm, the same core calls as the ROS graph.

Per decision step (Algorithm 2): s_t = P(o_{1:t}, l) -> [policy] sample K candidates conditioned on
l (+) g -> score E_feas, select / resample -> execute `execute_steps` actions -> s_{t+1} -> delta_t
vs tau_delta -> guidance g. Or, for data collection, the scripted (or noisy) expert acts. Every step
becomes one Transition record (graph.records), handed to `sink` (e.g. a BagWriter) together with
the per-step decision messages when `sink_decisions` is set.

Episodes are identified by (task, seed): the scene, the instruction and the disturbance schedule
are functions of the seed alone, so every variant sees the same initial conditions.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from physreflect_ros.core.controller import Controller
from physreflect_ros.graph.records import TRANSITION_TOPIC, TRANSITION_TYPE, transition_record

# sink(topic, typename, plain, stamp_ns)
Sink = Callable[[str, str, dict[str, Any], int], None]
# expert: the clean scripted expert; noisy_expert: its actions perturbed (and recorded perturbed);
# dart: the clean expert's action is recorded as commanded but executed with injected correlated
# noise (sim.tasks.base.DartNoise), so the labels show how the expert corrects deviations
# dagger: the policy (controller) acts on a fraction 1 - dagger_beta of the steps, the clean expert on
# the rest, and the expert's action is recorded as commanded at every step: the expert's labels on the
# states the policy itself visits (DAgger, Ross et al., 2011). The labeller is the re-planning expert
# (sim.env.Expert(replan=True)) where the task has one: it chooses each phase from the state, so after
# the policy drops the object or closes on nothing its labels are the recovery, not the rest of a
# script that assumes the object is still in hand
SOURCES = ("policy", "expert", "noisy_expert", "dart", "dagger")
# what hands the arm to the re-planning expert in a policy episode (eval.recovery's headroom study)
TAKEOVER_TRIGGERS = ("push", "flag")


@dataclass(frozen=True)
class Takeover:
    """A recovery by the re-planning expert: after each trigger it acts for `steps` control steps,
    planning from the state it finds, and then the policy goes on.

    trigger 'push': a push fired in the step (a detector that never misses nor errs);
    'flag': the step's delta_t exceeded tau_delta (the method's own discrepancy test).
    """

    trigger: str
    steps: int
    record: bool = False  # keep each takeover's states and the expert's actions (EpisodeResult.takeover_log)

    def __post_init__(self) -> None:
        if self.trigger not in TAKEOVER_TRIGGERS or self.steps < 1:
            msg = f"takeover needs a trigger in {TAKEOVER_TRIGGERS} and steps >= 1, got {self.trigger!r}, {self.steps}"
            raise ValueError(msg)


@dataclass
class EpisodeResult:
    """Outcome of one episode."""

    task: str
    seed: int
    episode_id: int
    source: str
    variant: str
    instruction: str
    success: bool = False
    steps: int = 0
    stage_names: tuple[str, ...] = ()
    stages_done: list[bool] = field(default_factory=list)
    resamples: int = 0
    reflections: int = 0
    discrepancies: int = 0
    infeasible_steps: int = 0  # executed with energy above tau_E (relax/hold/policy fallback)
    clamped_steps: int = 0
    events: list[dict[str, Any]] = field(default_factory=list)
    failed: bool = False
    wall_s: float = 0.0
    decision_ms: list[float] = field(default_factory=list)
    energies: list[float] = field(default_factory=list)
    delta_norms: list[float] = field(default_factory=list)
    takeovers: int = 0  # recoveries the re-planning expert started (Takeover)
    expert_steps: int = 0  # steps it acted in them
    # Takeover(record=True): per takeover, the step it began, the guidance token the reflection asked
    # for at the trigger ("" without one), and the states s_t and the expert's commanded actions
    takeover_log: list[dict[str, Any]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (no per-step lists)."""
        return {
            "task": self.task, "seed": self.seed, "episode_id": self.episode_id, "source": self.source,
            "variant": self.variant, "success": self.success, "steps": self.steps,
            "stages": dict(zip(self.stage_names, self.stages_done, strict=False)),
            "resamples": self.resamples, "reflections": self.reflections, "discrepancies": self.discrepancies,
            "infeasible_steps": self.infeasible_steps, "clamped_steps": self.clamped_steps,
            "disturbances": [f"{e['kind']}@{e['step']}" for e in self.events if e.get("kind") != "stage"],
            "wall_s": round(self.wall_s, 4),
            "decision_ms_median": float(np.median(self.decision_ms)) if self.decision_ms else math.nan,
        }


def run_episode(
    task: str,
    seed: int,
    *,
    source: str = "policy",
    controller: Controller | None = None,
    disturbances: Any = None,
    episode_id: int = 0,
    max_steps: int | None = None,
    sink: Sink | None = None,
    record_sim_state: bool = True,
    expert_rng: np.random.Generator | None = None,
    mjcf_path: str | None = None,
    dart_scale: float = 1.0,
    dagger_beta: float = 0.5,
    perception: str = "privileged",
    camera_track: Mapping[str, float] | None = None,
    takeover: Takeover | None = None,
) -> EpisodeResult:
    """Run one episode in-process and return its result; each step's Transition goes to `sink`.

    perception 'camera': the objects in the state come from the rendered RGB-D camera (sim.camera);
    camera_track: its track bounds (graph.params.camera_track_params; None: the defaults).
    takeover (source 'policy' only): the re-planning expert recovers after each trigger.
    """
    from physreflect_ros.sim.env import make_env

    if source not in SOURCES:
        msg = f"source must be one of {SOURCES}, got {source!r}"
        raise ValueError(msg)
    if source in ("policy", "dagger") and controller is None:
        msg = f"source {source!r} needs a Controller"
        raise ValueError(msg)
    if takeover is not None:
        from physreflect_ros.sim.env import replans

        if source != "policy":
            msg = f"a takeover hands a policy episode to the expert; source is {source!r}"
            raise ValueError(msg)
        if not replans(task):
            msg = f"task {task!r} has no re-planning expert to take over (Task.replan_phase)"
            raise ValueError(msg)
    t0 = time.perf_counter()
    env = make_env(task, seed, disturbances, mjcf_path, perception=perception, camera_track=camera_track)
    env.reset()
    expert = None
    dart = None
    if source != "policy":
        rng = expert_rng if expert_rng is not None else np.random.default_rng(seed)
        expert = env.expert(rng=rng, noisy=source == "noisy_expert", replan=source == "dagger")
        if source == "dart":
            from physreflect_ros.sim.tasks.base import DartNoise

            dart = DartNoise(rng, dart_scale)
        mix_rng = np.random.default_rng([seed, 0xDA66E7])  # which steps the expert takes
    variant = controller.config.variant if controller is not None else "expert"
    if controller is not None:
        controller.start_episode(seed, env.instruction)
    res = EpisodeResult(task, seed, episode_id, source, variant if source == "policy" else source,
                        env.instruction, stage_names=tuple(env.stages))
    limit = env.max_steps if max_steps is None else min(max_steps, env.max_steps)
    digest = env.state_spec.digest
    s_t = env.abstract_state()
    step = 0
    done = False
    recovery = None  # the expert of the takeover under way
    recovery_left = 0
    takeover_rng = np.random.default_rng([seed, 0x7A6E]) if takeover is not None else None  # the takeovers' expert
    while not done and env.step_count < limit:
        sim_state = env.get_sim_state() if record_sim_state else None
        td = time.perf_counter()
        decision = None
        if recovery is not None:
            commanded = np.asarray(recovery.act(env), dtype=np.float32)[None]
            instruction, token = env.instruction, ""
            if takeover is not None and takeover.record:
                res.takeover_log[-1]["states"].append(np.asarray(s_t, dtype=np.float32))
                res.takeover_log[-1]["commanded"].append(commanded[0].copy())
            recovery_left -= 1
            res.expert_steps += 1
            if recovery_left <= 0:
                recovery = None
        elif source == "policy":
            decision = controller.decide(s_t, step)  # type: ignore[union-attr]
            seg = decision.selection.segment
            n = min(controller.config.execute_steps, seg.shape[0])  # type: ignore[union-attr]
            commanded = np.asarray(seg[:n], dtype=np.float32)
            if decision.selection.fallback is not None and decision.selection.fallback.value == "hold":
                # hold like arm_driver does: one zero-motion action keeping the gripper as it is
                commanded = np.zeros((1, 7), dtype=np.float32)
                commanded[0, 6] = env.gripper_cmd
            # guidance changes only between steps, so every attempt of a step shares one instruction
            instruction, token = decision.requests[-1].instruction, decision.requests[-1].guidance_token
        else:
            # float32 like every action that crosses a topic, so a replay executes the same numbers
            commanded = np.asarray(expert.act(env), dtype=np.float32)[None]  # type: ignore[union-attr]
            instruction, token = env.instruction, ""
        executed = commanded
        if dart is not None:
            executed = np.asarray(dart.perturb(commanded[0]), dtype=np.float32)[None]
        if source == "dagger" and mix_rng.random() >= dagger_beta:
            decision = controller.decide(s_t, step)  # type: ignore[union-attr]
            executed = np.asarray(decision.selection.segment[:1], dtype=np.float32)
            decision = None  # the record describes the expert's label, not a policy decision
        res.decision_ms.append((time.perf_counter() - td) * 1e3)
        applied, clamped = [], False
        stage_before = env.completed
        out = None
        for a in executed:
            out = env.step(a.astype(np.float64))
            applied.append(np.asarray(out.info["action_applied"], dtype=np.float32))
            clamped |= bool(out.clamped)
            res.events.extend(e for e in out.info["events"] if e.get("kind") != "stage")
            if out.done:
                break
        if out is None:  # unreachable: commanded always has at least one row
            msg = "no action was executed"
            raise RuntimeError(msg)
        s_next = env.abstract_state()
        stage_advanced = env.completed > stage_before
        energy, tau_e, attempts = math.nan, math.inf, 1
        s_hat = None
        d = None
        reflection = None
        if decision is not None and controller is not None:
            sel = decision.selection
            energy, tau_e, attempts = sel.energy, controller.tau_e, sel.attempts
            s_hat = controller.predicted_next(sel.predicted_states)
            d, reflection = controller.reflect(s_t, sel.segment, s_next, s_hat, instruction)
            controller.after_step(stage_advanced, reflection)
            res.resamples += attempts - 1
            res.infeasible_steps += int(not sel.feasible)
        if takeover is not None and recovery is None and not out.done:
            pushed = any(e.get("kind") == "push" for e in out.info["events"])
            fired = pushed if takeover.trigger == "push" else bool(d is not None and d.exceeded)
            if fired:
                # a fresh expert each time: it plans from the state it finds, not from its script's place
                recovery = env.expert(rng=takeover_rng, replan=True)
                recovery_left = takeover.steps
                res.takeovers += 1
                if takeover.record:
                    res.takeover_log.append({
                        "start": step + 1, "token": reflection.token if reflection else "",
                        "a_fail": np.asarray(commanded[0], dtype=np.float32),
                        "delta": np.asarray(d.delta if d is not None else np.zeros_like(s_t), dtype=np.float32),
                        "instruction": env.instruction, "states": [], "commanded": []})
        res.reflections += int(reflection is not None)
        res.discrepancies += int(d is not None and d.exceeded)
        res.clamped_steps += int(clamped)
        if not math.isnan(energy):
            res.energies.append(energy)
        if d is not None:
            res.delta_norms.append(d.norm)
        # the step limit ends the episode like the task's own cap does (the graph's driver does the same)
        done = bool(out.done) or env.step_count >= limit
        rec = transition_record(
            stamp_ns=time.time_ns(), episode_id=episode_id, step_id=step, task=task, variant=res.variant,
            source=source, s_t=s_t, actions=np.stack(applied), commanded_actions=commanded[: len(applied)],
            s_next=s_next, s_hat_next=s_hat, delta_norm=d.norm if d else math.nan,
            tau_delta=controller.tau_delta.global_ if controller is not None and controller.tau_delta else math.nan,
            exceeded=d.exceeded if d else None, energy=energy, tau_e=tau_e, attempts=attempts,
            reflection_triggered=reflection is not None,
            new_guidance_token=reflection.token if reflection is not None else "",
            instruction=instruction, guidance_token=token,
            stage_index=out.stage, stage_name=out.stage_name, stage_advanced=stage_advanced,
            success=out.success, done=done, clamped=clamped, diagnostics=out.info["diagnostics"],
            sim_state=sim_state, layout_digest=digest,
        )
        if sink is not None:
            sink(TRANSITION_TOPIC, TRANSITION_TYPE, rec, rec_stamp(rec))
        res.success = bool(out.success)
        res.failed = bool(out.info.get("failed", False))
        res.stages_done = list(out.info["stage_success"])
        s_t = s_next
        step += 1
    res.steps = step
    res.wall_s = time.perf_counter() - t0
    return res


def rec_stamp(rec: dict[str, Any]) -> int:
    """A record's header stamp in ns."""
    st = rec["header"]["stamp"]
    return int(st["sec"]) * 1_000_000_000 + int(st["nanosec"])


def episode_seed(base_seed: int, task: str, index: int) -> int:
    """Seed of episode `index` of `task` in a run with `base_seed`: the same for every variant (paired)."""
    from physreflect_ros.sim.perception import TASK_NAMES

    t = TASK_NAMES.index(task) if task in TASK_NAMES else sum(map(ord, task))
    return int(np.random.SeedSequence([int(base_seed) & 0xFFFFFFFF, t, int(index)]).generate_state(1)[0] % (2**31))
