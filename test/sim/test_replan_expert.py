"""The re-planning expert (DAgger's labeller): same job as the script, and it recovers where the script cannot."""

from __future__ import annotations

import numpy as np
import pytest

from physreflect_ros.sim import ConfigError, make_env, run_episode
from physreflect_ros.sim.env import replans

REPLANNING = ("drawer_cycle", "lid_open")


def test_which_tasks_replan() -> None:
    """drawer_cycle and lid_open have replan phases; the others fall back to their script."""
    assert [t for t in ("table_busy", "drawer_cycle", "lid_open", "shelf_insert", "part_assembly") if replans(t)] == [
        *REPLANNING]
    with pytest.raises(ConfigError, match="unknown task"):
        replans("juggle")


@pytest.mark.parametrize("task", REPLANNING)
def test_replanning_expert_solves_clean_episodes(task: str) -> None:
    """From the start state, the phase-by-phase expert does the task like the script does."""
    env = make_env(task, 11)
    r = run_episode(env, env.expert(replan=True))
    assert r["success"] and all(r["stage_success"]), r
    assert env.physics.warnings() == {}


def test_fallback_is_the_script() -> None:
    """A task without replan phases gives the script's actions, step for step."""
    a_env, b_env = make_env("table_busy", 4), make_env("table_busy", 4)
    a_env.reset()
    b_env.reset()
    a, b = a_env.expert(), b_env.expert(replan=True)
    for _ in range(30):
        x, y = a.act(a_env), b.act(b_env)
        np.testing.assert_array_equal(x, y)
        a_env.step(x)
        b_env.step(y)


def _drop_then_finish(task: str, seed: int, replan: bool) -> tuple[bool, bool]:
    """Run the script until the object is lifted, open the gripper over it (a policy's drop), then
    hand the arm to an expert; returns (the drop happened, the episode succeeded)."""
    env = make_env(task, seed)
    env.reset()
    t = env.task
    script = env.expert()
    lifted_at = 2 if task == "lid_open" else 3  # stage after which the object is carried
    for _ in range(env.max_steps):
        if env.completed >= lifted_at - 1 and t.pinched("object") and t.body_pos("object")[2] > 0.1:
            break
        env.step(script.act(env))
    else:
        pytest.fail("the script never lifted the object")
    for _ in range(12):
        res = env.step(np.array([0, 0, 0, 0, 0, 0, 0.0]))
    dropped = not t.pinched("object") and not res.done
    # the script carries on where it was (as DAgger's labeller did), the re-planner starts from this state
    finisher = env.expert(replan=True) if replan else script
    while not res.done:
        res = env.step(finisher.act(env))
    return dropped, bool(res.success)


@pytest.mark.parametrize("task", REPLANNING)
def test_replanning_expert_recovers_from_a_drop(task: str) -> None:
    """After the object is dropped mid-carry, the re-planning expert grasps it again and finishes;
    the script, which carries on carrying an empty gripper (what DAgger labelled with before), does not."""
    dropped, ok = _drop_then_finish(task, 5, replan=True)
    assert dropped and ok
    dropped, ok = _drop_then_finish(task, 5, replan=False)
    assert dropped and not ok
