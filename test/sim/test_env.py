"""Scenes compile and stay warning-free, determinism, save/restore, action validation, state layout."""

from __future__ import annotations

import numpy as np
import pytest

from physreflect_ros.sim import (
    STATE_SPEC,
    TASKS,
    ActionError,
    ConfigError,
    DisturbanceConfig,
    StateError,
    make_env,
    make_expert,
    perceive,
    run_episode,
)

ALL = sorted(TASKS)


@pytest.mark.parametrize("task", ALL)
def test_scene_random_controls_no_warnings(task: str) -> None:
    """Random actions (including clamped ones) never trigger a MuJoCo warning, NaN or deep penetration."""
    env = make_env(task, 3)
    rng = np.random.default_rng(0)
    for _ in range(40):
        a = np.concatenate([rng.uniform(-0.08, 0.08, 3), rng.uniform(-0.4, 0.4, 3), rng.uniform(-0.2, 1.2, 1)])
        res = env.step(a)
        assert res.info["warnings"] == {}, res.info["warnings"]
        assert np.all(np.isfinite(env.physics.data.qpos)) and np.all(np.isfinite(env.physics.data.qvel))
        assert res.info["diagnostics"]["max_penetration"] < 0.02
    assert env.physics.warnings() == {}


@pytest.mark.parametrize("task", ALL)
def test_expert_succeeds(task: str) -> None:
    """The scripted expert solves two seeded episodes of every task through real contact physics,
    well inside the step budget: every task gives about 4x the expert's episode, so a policy that is
    slower than the expert still has time (drawer_cycle and lid_open once had 1.6-1.9x, then 3x)."""
    env = make_env(task, 11)
    expert = make_expert(task)
    for _ in range(2):
        r = run_episode(env, expert)
        assert r["success"], (task, r)
        assert all(r["stage_success"])
        assert env.physics.warnings() == {}
        assert 3.2 <= TASKS[task].max_steps / r["steps"] <= 4.8, (task, r["steps"], TASKS[task].max_steps)


@pytest.mark.parametrize("level", [None, "strong"])
def test_same_seed_same_trajectory(level: str | None) -> None:
    """Two environments with the same seed produce bit-identical trajectories (also under disturbances)."""
    runs = []
    for _ in range(2):
        env = make_env("drawer_cycle", 5, level)
        expert = make_expert("drawer_cycle")
        states = [env.get_sim_state()]
        for _ in range(30):
            env.step(expert.act(env))
            states.append(env.get_sim_state())
        runs.append((np.stack(states), env.abstract_state(), env.instruction))
    assert np.array_equal(runs[0][0], runs[1][0])
    assert np.array_equal(runs[0][1], runs[1][1])
    assert runs[0][2] == runs[1][2]


@pytest.mark.parametrize("task", ["lid_open", "part_assembly"])
def test_save_restore_replays_step_exactly(task: str) -> None:
    """Restoring a recorded state and re-applying its action reproduces the next state bit for bit."""
    env = make_env(task, 2, "strong")
    expert = make_expert(task)
    for _ in range(12):
        env.step(expert.act(env))
    saved = env.get_sim_state()
    action = expert.act(env)
    r1 = env.step(action)
    after = env.get_sim_state()
    s1 = env.abstract_state()
    for _ in range(3):
        env.step(expert.act(env))
    env.set_sim_state(saved)
    r2 = env.step(action)
    assert np.array_equal(env.get_sim_state(), after)
    assert np.array_equal(env.abstract_state(), s1)
    assert r1.stage == r2.stage and r1.info["events"] == r2.info["events"]
    # a fresh environment (other seed) rebuilds the recorded episode's scene from the state alone
    other = make_env(task, 99, "strong")
    other.set_sim_state(saved)
    other.step(action)
    assert np.array_equal(other.get_sim_state(), after)


def test_set_sim_state_rejects_garbage() -> None:
    """A malformed state raises StateError."""
    env = make_env("shelf_insert", 0)
    with pytest.raises(StateError):
        env.set_sim_state(np.zeros(3))
    s = env.get_sim_state()
    with pytest.raises(StateError):
        env.set_sim_state(s[:-1])


def test_invalid_actions() -> None:
    """NaN/inf and wrong shapes raise ActionError; out-of-range values are clamped and reported."""
    env = make_env("table_busy", 0)
    for bad in (np.full(7, np.nan), np.array([0, 0, 0, 0, 0, np.inf, 0.0]), np.zeros(6), np.zeros((7, 1)), "x"):
        with pytest.raises(ActionError):
            env.step(bad)  # type: ignore[arg-type]
    res = env.step(np.array([0.5, 0, 0, 0, 0, 0, 2.0]))
    assert res.clamped and "dpos_range" in res.clamp_reasons and "gripper_range" in res.clamp_reasons
    res = env.step(np.array([0, 0, -0.05, 0, 0, 0, 0.0]))
    for _ in range(10):
        res = env.step(np.array([0, 0, -0.05, 0, 0, 0, 0.0]))
    assert "workspace" in res.clamp_reasons
    assert np.all(np.isfinite(env.get_sim_state()))
    res = env.step(np.zeros(7))
    assert not res.clamped and res.clamp_reasons == ()


def test_state_layout_same_for_all_tasks() -> None:
    """The abstract state is float32, 30-60 dims, identical layout; unused slots are zero with presence 0."""
    assert 30 <= STATE_SPEC.dim <= 60
    for task in ALL:
        env = make_env(task, 1)
        assert env.state_spec.digest == STATE_SPEC.digest
        s = env.abstract_state()
        assert s.dtype == np.float32 and s.shape == (STATE_SPEC.dim,)
        assert np.all(np.isfinite(s))
        task_block = s[STATE_SPEC.block("task")]
        assert task_block.sum() == 1.0 and task_block[ALL.index(task) if False else list(TASKS).index(task)] == 1.0
        assert np.array_equal(perceive(env.history, env.instruction), s)
        res = env.step(np.zeros(7))
        assert res.stage_name == env.stages[0]
    shelf = make_env("shelf_insert", 0).abstract_state()
    assert np.all(shelf[STATE_SPEC.block("obj1")] == 0.0)
    assert np.all(shelf[STATE_SPEC.block("articulation")] == 0.0)


def test_instruction_seeded() -> None:
    """Instructions come from templates and depend on the seed only."""
    a, b = make_env("table_busy", 4), make_env("table_busy", 4)
    assert a.instruction == b.instruction and "container" in a.instruction


def test_config_errors() -> None:
    """Unknown task, level, bad disturbance values and a missing arm MJCF raise ConfigError."""
    with pytest.raises(ConfigError):
        make_env("nope", 0)
    with pytest.raises(ConfigError):
        make_env("table_busy", 0, "hurricane")
    with pytest.raises(ConfigError):
        DisturbanceConfig(push=-1.0)
    with pytest.raises(ConfigError):
        make_env("table_busy", 0, mjcf_path="/nonexistent/arm.xml")
    with pytest.raises(ConfigError):
        make_expert("table_busy", noisy=True)


def test_strong_disturbances_fire_and_are_reported() -> None:
    """Under the strong level, model and step disturbances appear in the episode events."""
    env = make_env("table_busy", 0, "strong")
    r = run_episode(env, make_expert("table_busy"))
    kinds = {e["kind"] for e in r["events"]}
    assert {"friction", "mass", "actuator_bias"} <= kinds
    assert all("step" in e for e in r["events"])


def test_noisy_expert_runs() -> None:
    """The noisy expert is seeded by its generator and produces finite actions."""
    env = make_env("shelf_insert", 0)
    e1 = make_expert("shelf_insert", noisy=True, rng=np.random.default_rng(1))
    acts = [e1.act(env) for _ in range(3)]
    assert all(a.shape == (7,) and np.all(np.isfinite(a)) for a in acts)


def test_slip_events_restore_pad_friction() -> None:
    """A slip event makes the pads slippery for one step only; the model is unchanged afterwards."""
    from dataclasses import replace

    from physreflect_ros.sim import LEVELS

    cfg = replace(LEVELS["none"], slip=20.0, slip_prob=1.0)
    env = make_env("part_assembly", 0, cfg)
    pads = list(env.physics.pad_ids)
    before = env.physics.model.geom_friction[pads].copy()
    r = run_episode(env, make_expert("part_assembly"))
    assert any(e["kind"] == "slip" for e in r["events"])
    assert np.array_equal(env.physics.model.geom_friction[pads], before)


def test_explicit_arm_mjcf_path() -> None:
    """mjcf_path may point at an arm MJCF following the naming contract (here: the bundled one)."""
    from physreflect_ros.sim.physics import DEFAULT_ARM

    env = make_env("table_busy", 0, mjcf_path=str(DEFAULT_ARM))
    assert env.step(np.zeros(7)).info["warnings"] == {}


def test_noise_only_levels_keep_a_levels_noise_and_drop_its_failure_causes() -> None:
    from dataclasses import fields

    from physreflect_ros.sim.disturbances import LEVELS, NOISE_KEYS, resolve

    for name in ("mild", "strong"):
        full, noise = LEVELS[name], resolve(f"{name}_noise")
        for f in fields(full):
            if f.name == "tags":
                continue
            expect = getattr(full, f.name) if f.name in NOISE_KEYS else getattr(LEVELS["none"], f.name)
            assert getattr(noise, f.name) == expect, (name, f.name)
        assert noise.active and noise.push == 0 and noise.slip == 0 and noise.sensor_noise > 0


def test_cli_level_names_match_the_simulator_levels() -> None:
    from physreflect_ros.cli.levels import LEVEL_NAMES as CLI_LEVELS
    from physreflect_ros.sim.disturbances import LEVEL_NAMES, LEVELS

    assert CLI_LEVELS == LEVEL_NAMES == tuple(LEVELS)


@pytest.mark.parametrize(("task", "body", "release"), [("table_busy", "target", 0), ("drawer_cycle", "object", 1)])
def test_expert_lets_go_only_once_the_object_rests_on_the_floor(task: str, body: str, release: int) -> None:
    """set_down: the expert opens the gripper over the container / drawer only when the floor has
    stopped the object (a mid-air release point was one the cloned policy hovered around)."""
    from physreflect_ros.sim.tasks.drawer_cycle import DRAWER_FLOOR
    from physreflect_ros.sim.tasks.table_busy import FLOOR

    for seed in (0, 1):
        env = make_env(task, seed)
        env.reset()
        expert = make_expert(task)
        opens = 0
        closed = False
        for _ in range(env.max_steps):
            a = expert.act(env)
            if closed and a[6] < 0.5:  # a release: the first open command after a closed one
                if opens == release:
                    t = env.task
                    if task == "table_busy":
                        floor, half = t.container[2] + FLOOR, t.target_half[2]
                    else:
                        floor, half = t.body_pos("drawer")[2] + DRAWER_FLOOR, t.obj_half[2]
                    bottom = t.body_pos(body)[2] - half
                    assert floor - 0.002 < bottom < floor + 0.003, (
                        f"{task} seed {seed}: let go {bottom - floor:+.4f} m above the floor")
                    break
                opens += 1
            closed = a[6] > 0.5
            if env.step(a).done:
                break
        else:
            pytest.fail(f"{task} seed {seed}: the expert never made release {release}")
