"""Gym-like environment: make_env(task, seed, disturbances) -> Env with reset/step/save/restore.

Control at 10 Hz over 500 Hz physics (see physics.py for the action space and clamping). Each
reset draws a fresh episode seed from (env seed, episode index), rebuilds the randomized scene
from it, and every disturbance draw is a pure function of (episode seed, step), so
get_sim_state/set_sim_state replay any recorded step bit for bit.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from physreflect_ros.perception.estimator import (
    OCCLUDED_MAX_S,
    CameraPerception,
    EntityEstimate,
    Frame,
    apply_estimates,
    gripper_holds,
)
from physreflect_ros.sim import disturbances as dist
from physreflect_ros.sim.camera import RgbdRenderer, camera_model, tag_map, texture_assets
from physreflect_ros.sim.errors import ActionError, ConfigError, StateError
from physreflect_ros.sim.perception import HISTORY_LEN, STATE_SPEC, Obs, perceive
from physreflect_ros.sim.physics import (
    N_CHUNKS,
    N_SUBSTEPS,
    PHYSICS_DT,
    RAMP_CHUNKS,
    ControlReport,
    Physics,
    build_scene_xml,
)
from physreflect_ros.sim.tasks import TASKS
from physreflect_ros.sim.tasks.base import ExpertNoise, Task
from physreflect_ros.state_spec import StateSpec

STATE_VERSION = 1.0
PERCEPTION_SOURCES = ("privileged", "camera")
CAMERA_SIZE = (960, 720)  # width, height of the perception camera (px): a 3 cm face is ~40 px wide
_HEADER = 5  # version, episode seed, step, completed stages, gripper command


@dataclass
class StepResult:
    """Outcome of one control step."""

    obs: Obs
    stage: int  # completed stages == index of the current stage
    stage_name: str  # name of the current stage, 'done' once all are completed
    success: bool
    done: bool
    clamped: bool
    clamp_reasons: tuple[str, ...]
    info: dict[str, Any] = field(default_factory=dict)


class Env:
    """One task's simulated episode loop (build with make_env)."""

    def __init__(
        self,
        task: str,
        seed: int,
        disturbances: dist.DisturbanceConfig | str | None = None,
        mjcf_path: str | os.PathLike[str] | None = None,
        *,
        perception: str = "privileged",
        camera: str = "overhead",
        camera_size: tuple[int, int] = CAMERA_SIZE,
        depth_noise: float = 0.0,
        shadows: bool = False,
        camera_track: Mapping[str, float] | None = None,
    ) -> None:
        _check_task(task)
        if perception not in PERCEPTION_SOURCES:
            msg = f"perception must be one of {PERCEPTION_SOURCES}, got {perception!r}"
            raise ConfigError(msg)
        # perception 'camera': the free objects' positions come from the rendered RGB-D camera
        # (perception/estimator.py) instead of the simulator's poses; everything else is unchanged
        self.perception = perception
        self.camera = camera
        self.camera_size = (int(camera_size[0]), int(camera_size[1]))
        self.depth_noise = float(depth_noise)  # depth std (m) at 1 m, growing with z^2 as a stereo camera's
        self.shadows = bool(shadows)
        self.camera_track = dict(camera_track or {})  # occluded_max_s, held_max_s of the track
        self.camera_perception: CameraPerception | None = None
        self._rgbd: RgbdRenderer | None = None
        self.last_frame: Frame | None = None
        self.last_estimates: dict[str, EntityEstimate] = {}
        self.render_s = 0.0
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
            msg = f"seed must be an int, got {type(seed).__name__}"
            raise ConfigError(msg)
        self.task_name = task
        self.seed = int(seed)
        self.disturbances = dist.resolve(disturbances)
        self.mjcf_path = mjcf_path
        self.episode = -1
        self.episode_seed = -1
        self.physics: Physics
        self.task: Task
        self._built_seed = -1
        self._history: list[Obs] = []
        self.events: list[dict[str, Any]] = []
        self.reset()

    # ---- properties -----------------------------------------------------------------------------
    @property
    def stages(self) -> tuple[str, ...]:
        """Ordered stage names of the task."""
        return TASKS[self.task_name].stages

    @property
    def instruction(self) -> str:
        """Language instruction of the current episode (seeded template)."""
        return self.task.instruction

    @property
    def state_spec(self) -> StateSpec:
        """Layout of the abstract state (same for every task)."""
        return STATE_SPEC

    @property
    def max_steps(self) -> int:
        """Episode length cap in control steps."""
        return TASKS[self.task_name].max_steps

    # ---- episode ----------------------------------------------------------------------------
    def _build(self, episode_seed: int) -> None:
        """(Re)build the randomized scene of an episode seed; deterministic in the seed."""
        rng = np.random.default_rng([episode_seed, 1])
        self.task = TASKS[self.task_name](rng)
        bodies = self.task.bodies_xml()
        tex_xml, tex_files = texture_assets(self.task)  # the tags the camera sees (visual only)
        xml = build_scene_xml(self.task_name, bodies, self.task.extras_xml(), self.mjcf_path, tex_xml)
        self.physics = Physics(xml, tex_files)
        self.task.bind(self.physics)
        if self.perception == "camera":
            if self._rgbd is not None:
                self._rgbd.close()
            self._rgbd = RgbdRenderer(self.physics, *self.camera_size, shadows=self.shadows)
        self._apply_model_disturbances(np.random.default_rng([episode_seed, 2]))
        self._built_seed = episode_seed

    def _apply_model_disturbances(self, rng: np.random.Generator) -> None:
        cfg = self.disturbances
        m = self.physics.model
        self.bias = rng.uniform(-cfg.actuator_bias, cfg.actuator_bias, 7) if cfg.actuator_bias > 0 else np.zeros(7)
        self._model_events: list[dict[str, Any]] = []
        movable = [m.body(n).id for n in self.task.movable_bodies()]
        if cfg.friction > 0:
            scale = rng.uniform(1.0 - cfg.friction, 1.0)
            for g in range(m.ngeom):
                if m.geom_bodyid[g] in movable or g in self.physics.pad_ids:
                    m.geom_friction[g, 0] *= scale
            self._model_events.append({"step": 0, "kind": "friction", "scale": float(scale)})
        if cfg.mass > 0:
            for b in movable:
                scale = rng.uniform(1.0, 1.0 + cfg.mass)
                m.body_mass[b] *= scale
                m.body_inertia[b] *= scale
            self._model_events.append({"step": 0, "kind": "mass", "max_scale": 1.0 + cfg.mass})
        if cfg.actuator_bias > 0:
            self._model_events.append({"step": 0, "kind": "actuator_bias", "bias": self.bias.tolist()})
        if cfg.friction > 0 or cfg.mass > 0:
            mujoco.mj_setConst(m, self.physics.data)

    def reset(self) -> Obs:
        """Start the next episode (new randomized scene) and return its first observation."""
        self.episode += 1
        ss = np.random.SeedSequence([self.seed, self.episode])
        self.episode_seed = int(ss.generate_state(1)[0] & 0x7FFFFFFF)
        self._build(self.episode_seed)
        p = self.physics
        p.set_home()
        p.forward()
        # let objects settle on their supports so step 0 starts at rest
        mujoco.mj_step(p.model, p.data, nstep=100)
        p.data.time = 0.0
        p.forward()
        self._tare = self._raw_wrench()
        self.step_count = 0
        self.completed = 0
        self.gripper_cmd = 0.0
        self.events = list(self._model_events)
        self.task.bind(p)
        if self.perception == "camera":  # after the settle: the clutter's anchors are its resting poses
            self.camera_perception = self._new_camera_perception()
        obs = self._observe()
        self._history = [obs]
        return obs

    # ---- step ---------------------------------------------------------------------------------
    def _validate(self, action: np.ndarray) -> np.ndarray:
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            msg = f"action must be a numeric array of shape (7,), got {action!r}"
            raise ActionError(msg) from exc
        if a.shape != (7,):
            msg = f"action must have shape (7,) = [dx, dy, dz, droll, dpitch, dyaw, gripper], got {a.shape}"
            raise ActionError(msg)
        if not np.all(np.isfinite(a)):
            msg = f"action contains NaN or infinite values: {a.tolist()}"
            raise ActionError(msg)
        return a

    def step(self, action: np.ndarray) -> StepResult:
        """Apply one action for one control period (0.1 s) and report the outcome."""
        a = self._validate(action)
        q_cmd, finger, report = self.physics.compute_command(a)
        return self._advance(q_cmd, finger, report)

    def step_joint_targets(self, q_target: np.ndarray, gripper: float) -> StepResult:
        """Servo toward joint targets (rad, (7,)) and a gripper command in [0, 1] for one control period."""
        # one trajectory point of a joint-trajectory controller: the same limits, disturbances and task
        # bookkeeping as step(), so only the command interface differs
        try:
            q = np.asarray(q_target, dtype=np.float64)
            g = float(gripper)
        except (TypeError, ValueError) as exc:
            msg = f"joint targets must be 7 numbers (rad) and gripper one number, got {q_target!r}, {gripper!r}"
            raise ActionError(msg) from exc
        if q.shape != (7,):
            msg = f"joint targets must have shape (7,) (rad, joint1..joint7), got {q.shape}"
            raise ActionError(msg)
        if not (np.all(np.isfinite(q)) and np.isfinite(g)):
            msg = f"joint targets or gripper contain NaN or infinite values: {q.tolist()}, {g}"
            raise ActionError(msg)
        q_cmd, finger, report = self.physics.joint_command(q, g)
        return self._advance(q_cmd, finger, report)

    def _advance(self, q_cmd: np.ndarray, finger: float, report: ControlReport) -> StepResult:
        """One control period toward servo targets: disturbances, the ramped servo command, stages, outcome."""
        p = self.physics
        m, d = p.model, p.data
        cfg = self.disturbances
        rng = dist.step_rng(self.episode_seed, self.step_count)
        step_events: list[dict[str, Any]] = []
        if cfg.actuator_noise > 0 or cfg.actuator_bias > 0:
            q_cmd = q_cmd + self.bias + rng.normal(0.0, cfg.actuator_noise, 7)
        self.gripper_cmd = float(report.action_applied[6])
        # external forces of this step (pushes, slip) live in xfrc_applied for the whole period
        d.xfrc_applied[:] = 0.0
        movable = self.task.push_bodies()
        if cfg.push > 0 and movable and rng.random() < cfg.push_prob:
            name = movable[int(rng.integers(len(movable)))]
            ang = rng.uniform(0, 2 * np.pi)
            mag = rng.uniform(0.5, 1.0) * cfg.push
            d.xfrc_applied[m.body(name).id, :3] = (mag * np.cos(ang), mag * np.sin(ang), 0.0)
            step_events.append({"step": self.step_count, "kind": "push", "body": name, "force": float(mag)})
        gb = self.task.grasp_body()
        slip_friction = None
        if cfg.slip > 0 and gb is not None and self.task.pinched(gb) and rng.random() < cfg.slip_prob:
            d.xfrc_applied[m.body(gb).id, 2] -= cfg.slip
            slip_friction = m.geom_friction[list(p.pad_ids), 0].copy()
            m.geom_friction[list(p.pad_ids), 0] *= dist.SLIP_FRICTION_SCALE
            step_events.append({"step": self.step_count, "kind": "slip", "body": gb, "force": float(cfg.slip)})
        q0 = d.ctrl[p.arm_act].copy()
        f0 = d.ctrl[p.finger_act].copy()
        chunk = N_SUBSTEPS // N_CHUNKS
        for k in range(N_CHUNKS):
            alpha = min(1.0, (k + 1) / RAMP_CHUNKS)
            d.ctrl[p.arm_act] = q0 + alpha * (q_cmd - q0)
            d.ctrl[p.finger_act] = f0 + alpha * (finger - f0)
            mujoco.mj_step(m, d, nstep=chunk)
        d.xfrc_applied[:] = 0.0
        if slip_friction is not None:
            # the slippery contact lasts one control step only; restoring keeps the model a function of the seed
            m.geom_friction[list(p.pad_ids), 0] = slip_friction
        p.forward()
        self.step_count += 1
        while self.completed < len(self.stages) and self.task.stage_done(self.completed):
            step_events.append({"step": self.step_count, "kind": "stage", "stage": self.stages[self.completed]})
            self.completed += 1
        self.events.extend(step_events)
        success = self.completed == len(self.stages) and self.task.final_ok()
        failed = self.task.failed()
        done = success or failed or self.step_count >= self.max_steps
        obs = self._observe()
        self._history = [*self._history, obs][-HISTORY_LEN:]
        warn = p.warnings()
        info: dict[str, Any] = {
            "events": step_events,
            "diagnostics": self.diagnostics(),
            "stage_success": [i < self.completed for i in range(len(self.stages))],
            "failed": failed,
            "warnings": warn,
            "action_applied": report.action_applied,
        }
        name = self.stages[self.completed] if self.completed < len(self.stages) else "done"
        return StepResult(obs, self.completed, name, bool(success), bool(done), report.clamped, report.reasons, info)

    # ---- observation --------------------------------------------------------------------------
    def _raw_wrench(self) -> np.ndarray:
        p = self.physics
        w = p.ft_wrench()
        rot = p.data.site_xmat[p.model.site("ft_site").id].reshape(3, 3)
        return np.concatenate([rot @ w[:3], w[3:]])

    def _observe(self) -> Obs:
        p = self.physics
        d = p.data
        rng = dist.step_rng(self.episode_seed, self.step_count + 1_000_000)
        noise = self.disturbances.sensor_noise
        slots = self.task.object_slots()
        objs = np.zeros((2, 3))
        goals = np.zeros((2, 3))
        present = np.zeros(2)
        for k, sl in enumerate(slots[:2]):
            if sl is not None:
                objs[k], goals[k] = sl
                present[k] = 1.0
        wrench = self._raw_wrench() - self._tare
        if noise > 0:
            objs = objs + rng.normal(0.0, noise, objs.shape) * present[:, None]
            wrench = wrench + rng.normal(0.0, 100.0 * noise, 6)
        if self.camera_perception is not None:
            objs, present, goals = self._camera_objects(objs, present, goals)
        art = self.task.articulation()
        return Obs(
            step=self.step_count,
            time=float(d.time),
            task=self.task_name,
            qpos=p.arm_q(),
            qvel=d.qvel[p.arm_dadr].copy(),
            tcp_pos=p.tcp_pos(),
            tcp_mat=p.tcp_mat(),
            gripper_opening=p.gripper_opening(),
            gripper_command=self.gripper_cmd,
            wrench=wrench,
            objects=objs,
            goals=goals,
            present=present,
            articulation=float(art) if art is not None else 0.0,
            articulation_present=art is not None,
            stage=self.completed,
            n_stages=len(self.stages),
        )

    def _new_camera_perception(self) -> CameraPerception:
        """A detector and a fresh track for the task's tags, with this env's track bounds."""
        track = self.camera_track
        return CameraPerception(tag_map(self.task), occluded_max_s=float(track.get("occluded_max_s", OCCLUDED_MAX_S)),
                                held_max_s=float(track.get("held_max_s", 10.0)))

    def _camera_objects(self, objs: np.ndarray, present: np.ndarray,
                        goals: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The object slots as the camera sees them now (render, detect, track)."""
        assert self._rgbd is not None and self.camera_perception is not None
        p = self.physics
        t0 = time.perf_counter()
        rgb, depth = self._rgbd.render(self.camera)
        self.render_s = time.perf_counter() - t0
        if self.depth_noise > 0:
            rng = dist.step_rng(self.episode_seed, self.step_count + 2_000_000)
            depth = (depth + rng.normal(0.0, self.depth_noise, depth.shape) * depth**2).astype(np.float32)
        frame = Frame(rgb, depth, camera_model(p, self.camera, *self.camera_size))
        est = self.camera_perception.update(frame, float(p.data.time), p.tcp_pos(), p.tcp_mat(),
                                            gripper_holds(self.gripper_cmd, p.gripper_opening()))
        self.last_frame, self.last_estimates = frame, est
        return apply_estimates(objs, present, goals, est, self.camera_perception.tag_map)

    @property
    def history(self) -> list[Obs]:
        """The last few observations (what perceive consumes)."""
        return list(self._history)

    def abstract_state(self) -> np.ndarray:
        """s_t = P(o_{1:t}, l) for the current step."""
        return perceive(self._history, self.instruction)

    def diagnostics(self) -> dict[str, Any]:
        """Privileged per-step diagnostics for a physics teacher: contact forces, slip, misalignment."""
        p = self.physics
        m, d = p.model, p.data
        pads = set(p.pad_ids)
        pad_force = 0.0
        total = 0.0
        max_pen = 0.0
        for i in range(d.ncon):
            c = d.contact[i]
            f = p.contact_force(i)
            total += abs(f[0])
            max_pen = max(max_pen, -float(c.dist))
            if int(c.geom1) in pads or int(c.geom2) in pads:
                pad_force += abs(f[0])
        out: dict[str, Any] = {
            "contact_force_total": total,
            "pad_force": pad_force,
            "max_penetration": max_pen,
            "ncon": int(d.ncon),
        }
        gb = self.task.grasp_body()
        if gb is not None:
            # slip: object velocity relative to the tcp while it is pinched
            vel = np.zeros(6)
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, m.body(gb).id, vel, 0)
            tv = np.zeros(6)
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, p.tcp_id, tv, 0)
            out["grasped"] = bool(self.task.pinched(gb))
            out["slip_speed"] = float(np.linalg.norm(vel[3:] - tv[3:])) if out["grasped"] else 0.0
        out.update(self.task.diagnostics())
        return out

    # ---- state ----------------------------------------------------------------------------
    def get_sim_state(self) -> np.ndarray:
        """Full physics + task state as float64: header (version, episode seed, step, stages, gripper) + MuJoCo."""
        head = np.array([STATE_VERSION, self.episode_seed, self.step_count, self.completed, self.gripper_cmd])
        return np.concatenate([head, self.physics.get_state()])

    def set_sim_state(self, state: np.ndarray) -> None:
        """Restore a state from get_sim_state (rebuilding the scene if it belongs to another episode)."""
        s = np.asarray(state, dtype=np.float64)
        if s.ndim != 1 or s.size < _HEADER or s[0] != STATE_VERSION:
            msg = "not a simulator state of this version (expected a 1-D array from get_sim_state)"
            raise StateError(msg)
        ep_seed = int(s[1])
        if ep_seed != self._built_seed:
            self._build(ep_seed)
            self.physics.set_home()
            self.physics.forward()
            mujoco.mj_step(self.physics.model, self.physics.data, nstep=100)
            self.physics.data.time = 0.0
            self.physics.forward()
            self._tare = self._raw_wrench()
        self.episode_seed = ep_seed
        self.physics.set_state(s[_HEADER:])
        self.step_count = int(s[2])
        self.completed = int(s[3])
        self.gripper_cmd = float(s[4])
        self.task.bind(self.physics)
        if self.perception == "camera":  # a restored state starts a fresh track: the old one saw another past
            self.camera_perception = self._new_camera_perception()
        obs = self._observe()
        self._history = [obs]

    # ---- expert & rendering ----------------------------------------------------------------------
    def expert(self, rng: np.random.Generator | None = None, noisy: bool = False, replan: bool = False) -> Expert:
        """Scripted expert of this task (noisy adds action noise, aiming bias and gripper glitches).

        replan: choose each phase from the current state (Task.replan_phase), where the task has them.
        """
        return Expert(self.task_name, noisy=noisy, rng=rng, replan=replan)

    def render(self, camera: str = "overhead", width: int = 640, height: int = 480) -> np.ndarray:
        """RGB image (H, W, 3) uint8 from a named camera; never called inside step.

        Headless machines need MUJOCO_GL=egl (or osmesa) in the environment before mujoco is first imported.
        """
        p = self.physics
        try:
            p.model.camera(camera)
        except KeyError:
            msg = f"unknown camera {camera!r}"
            raise ConfigError(msg) from None
        # one renderer per (model, size), kept: creating a GL context costs 100-400 ms here against
        # ~30 ms for the frame itself, so a 10 Hz camera could not keep up with a fresh one per frame
        key = (id(p.model), width, height)
        cached = self.__dict__.get("_renderer")
        if cached is None or cached[0] != key:
            if cached is not None:
                cached[1].close()
            self._renderer = (key, mujoco.Renderer(p.model, height, width))
        r = self._renderer[1]
        r.update_scene(p.data, camera=camera)
        return r.render().copy()

    def close(self) -> None:
        """Free the cached renderers (GL contexts), if any."""
        cached = self.__dict__.pop("_renderer", None)
        if cached is not None:
            cached[1].close()
        if self._rgbd is not None:
            self._rgbd.close()
            self._rgbd = None


class Expert:
    """Privileged scripted expert; act(env) returns the next action and restarts on each new episode.

    replan=True: after every phase the next one is chosen from the state (Task.replan_phase), so the
    expert recovers from a drop, a closed empty gripper or a half-open drawer instead of carrying on
    with its script; tasks without replan phases fall back to the script (replans() says which).
    """

    def __init__(
        self, task: str, noisy: bool = False, rng: np.random.Generator | None = None, replan: bool = False
    ) -> None:
        _check_task(task)
        if noisy and rng is None:
            msg = "a noisy expert needs a numpy Generator (rng)"
            raise ConfigError(msg)
        self.task_name = task
        self.noisy = noisy
        self.rng = rng
        self.replan = replan
        self._episode: tuple[int, int] | None = None
        self._script: Iterator[np.ndarray] | None = None

    def act(self, env: Env) -> np.ndarray:
        """Next action (7,) for env's current state."""
        key = (id(env), env.episode)
        if self._script is None or self._episode != key:
            noise = ExpertNoise(self.rng, 1.0 if self.noisy else 0.0)
            if self.replan and replans(self.task_name):
                self._script = _replanning(env, noise)
            else:
                self._script = env.task.script(env, noise)
            self._episode = key
        try:
            return np.asarray(next(self._script), dtype=np.float64)
        except StopIteration:
            # script finished: hold still with the gripper open
            return np.zeros(7)


def _check_task(task: str) -> None:
    # one message for Env, Expert and replans()
    if task not in TASKS:
        msg = f"unknown task {task!r}; known: {sorted(TASKS)}"
        raise ConfigError(msg)


def replans(task: str) -> bool:
    """Whether a task's expert can re-plan from any state (it implements Task.replan_phase)."""
    _check_task(task)
    return TASKS[task].replan_phase is not Task.replan_phase


def _replanning(env: Env, noise: ExpertNoise) -> Iterator[np.ndarray]:
    # endless: one phase after another, each chosen from the state the previous one left
    while True:
        n = 0
        for a in env.task.replan_phase(env, noise) or ():  # never None here: only tasks that replan()
            n += 1
            yield a
        if n == 0:
            # a phase with nothing to do (e.g. its target already reached): hold one step so the loop
            # always advances the simulation
            yield np.concatenate([np.zeros(6), [env.gripper_cmd]])


def make_env(
    task: str, seed: int, disturbances: dist.DisturbanceConfig | str | None = None, mjcf_path: str | None = None,
    *, perception: str = "privileged", camera_track: Mapping[str, float] | None = None,
) -> Env:
    """Build an environment for one of the five tasks (see TASKS); perception 'camera' estimates the objects."""
    return Env(task, seed, disturbances, mjcf_path, perception=perception, camera_track=camera_track)


def make_expert(task: str, noisy: bool = False, rng: np.random.Generator | None = None) -> Expert:
    """Scripted (or noisy) expert for a task."""
    return Expert(task, noisy=noisy, rng=rng)


def run_episode(env: Env, expert: Expert) -> dict[str, Any]:
    """Reset and run one expert episode; returns success, stage flags, steps and disturbance events."""
    env.reset()
    res = env.step(expert.act(env))
    while not res.done:
        res = env.step(expert.act(env))
    return {
        "success": res.success,
        "stage_success": res.info["stage_success"],
        "steps": env.step_count,
        "events": [e for e in env.events if e["kind"] != "stage"],
        "time": PHYSICS_DT * N_SUBSTEPS * env.step_count,
    }
