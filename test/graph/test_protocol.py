"""The episode protocol's rules (graph.protocol): who may start, stop or preempt the running episode."""

from __future__ import annotations

from physreflect_ros.graph.protocol import judge_start, judge_stop, new_token, who

A, B = "a" * 16, "b" * 16


def test_idle_starts_anyone() -> None:
    assert judge_start(None, 1, A, False).action == "start"
    assert judge_start(None, 1, "", False).action == "start"  # ros2 topic pub, no token


def test_a_start_while_another_runs_is_refused_unless_it_preempts() -> None:
    v = judge_start((1, A), 1, B, False)
    assert v.action == "refuse" and "episode 1 of run aaaaaaaa is running" in v.reason and "preempt" in v.reason
    assert judge_start((1, A), 2, A, False).action == "refuse"  # the owner too: its episode is not over
    assert judge_start((1, A), 1, A, True).action == "refuse"  # a repeated START is no preemption


def test_a_repeat_of_the_start_just_obeyed_is_ignored_not_refused_nor_rerun() -> None:
    v = judge_start((1, A), 1, A, False, recent=(1, A))
    assert v.action == "ignore" and "repeated START of episode 1 of run aaaaaaaa" in v.reason
    assert judge_start(None, 1, A, False, recent=(1, A)).action == "ignore"  # it ended already: not run again
    assert judge_start(None, 2, A, False, recent=(1, A)).action == "start"
    assert judge_start((1, A), 1, B, False, recent=(1, A)).action == "refuse"  # another run's START is no repeat
    v = judge_start((1, A), 7, B, True)
    assert v.action == "preempt" and v.reason == "preempted by episode 7 of run bbbbbbbb"


def test_only_the_owner_stops() -> None:
    assert judge_stop((3, A), 3, A) .action == "stop"
    v = judge_stop((3, A), 3, B)
    assert v.action == "refuse" and "belongs to run aaaaaaaa" in v.reason
    assert judge_stop((3, ""), 3, "").action == "stop"  # an anonymous run stops its own
    assert judge_stop((3, A), 4, A).action == "ignore" and judge_stop(None, 3, A).action == "ignore"


def test_tokens_differ_and_name_their_run() -> None:
    assert len({new_token() for _ in range(100)}) == 100 and len(new_token()) == 16
    assert who("") == "an anonymous sender" and who(A) == "run aaaaaaaa"
