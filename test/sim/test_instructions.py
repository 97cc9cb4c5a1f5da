"""Every instruction template names its own task for P's task one-hot, with or without guidance."""

from __future__ import annotations

import pytest

from physreflect_ros.core.guidance import TOKENS, augment
from physreflect_ros.sim.env import make_env
from physreflect_ros.sim.perception import TASK_NAMES, task_from_instruction


@pytest.mark.parametrize("task", TASK_NAMES)
def test_instruction_templates_name_their_task(task: str) -> None:
    seen = set()
    for seed in range(120):
        env = make_env(task, seed)
        env.reset()
        seen.add(env.instruction)
    assert len(seen) >= 3, f"{task}: only {len(seen)} distinct instructions"
    for ins in seen:
        assert task_from_instruction(ins) == task, ins
        for token in TOKENS:
            assert task_from_instruction(augment(ins, token)) == task, (ins, token)


def test_keywords_match_whole_words_only() -> None:
    # "slide" contains "lid": the substring match used to label this shelf_insert instruction lid_open
    assert task_from_instruction("slide the plate down into the narrow slot") == "shelf_insert"
    assert task_from_instruction("open the lid") == "lid_open"
