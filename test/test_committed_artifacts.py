"""Staleness cannot land: every committed model and result is what its pipeline stage made from the
committed inputs and parameters (params/pipeline.lock.json), and every report ran with the committed
checkpoints. A deliberately stale result is caught (tested on a copy)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from physreflect_ros.pipeline import spec
from physreflect_ros.pipeline.plan import check_committed, fingerprint_problems, read_lock

ROOT = Path(__file__).resolve().parents[1]


def _check(root: Path) -> list[str]:
    return check_committed(spec.load(root / spec.DEFAULT_SPEC), read_lock(root / spec.DEFAULT_LOCK), root)


def test_every_committed_model_and_result_is_current() -> None:
    problems = _check(ROOT)
    assert problems == [], "stale committed artifacts (rebuild with `physreflect reproduce`):\n" + "\n".join(problems)


def _copy(tmp: Path) -> Path:
    root = tmp / "repo"
    shutil.copytree(ROOT / "params", root / "params")
    ignore = shutil.ignore_patterns("episodes.jsonl", "train_state.pt")
    shutil.copytree(ROOT / "models", root / "models", ignore=ignore)
    shutil.copytree(ROOT / "results", root / "results", ignore=ignore)
    assert _check(root) == []  # the copy is as current as the repository
    return root


def test_a_hand_edited_result_is_stale(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    report = root / "results/main/report.md"
    report.write_text(report.read_text().replace("66.4", "76.4"))
    problems = _check(root)
    assert len(problems) == 1 and problems[0].startswith("eval_main: stale (output results/main differs")


def test_a_result_of_another_checkpoint_is_stale(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    cfg = root / "results/disturb_push/config.json"
    doc = json.loads(cfg.read_text())
    doc["fingerprint"]["checkpoints"]["full"] = "0" * 64
    cfg.write_text(json.dumps(doc))
    problems = fingerprint_problems(root)
    assert problems == [f"results/disturb_push ran with full checkpoint {'0' * 12}, but models/full/checkpoint.pt "
                        f"is {problems[0].rsplit(' ', 1)[-1]}"]
    assert any("eval_push" in p for p in _check(root))


def test_a_retrained_model_makes_its_readers_stale(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    ck = root / "models/full/checkpoint.pt"
    ck.write_bytes(ck.read_bytes() + b"\\0")
    stale = {p.split(":")[0] for p in _check(root) if ": stale" in p}
    # the model's own stage, and every stage that reads it
    assert {"calibrate_policy", "collect_failures_none", "collect_failures_push", "phase2", "eval_main",
            "eval_push"} <= stale


def test_touching_one_parameter_lists_exactly_the_stages_downstream(tmp_path: Path) -> None:
    from physreflect_ros.pipeline.plan import plan

    root = _copy(tmp_path)
    pipe = spec.load(root / spec.DEFAULT_SPEC)
    lock = read_lock(root / spec.DEFAULT_LOCK)
    assert [s.name for s in plan(pipe, lock, root) if s.runs] == []
    train = root / "params/train.yaml"
    train.write_text(train.read_text().replace("epochs_refine: 10", "epochs_refine: 11"))
    expected = [n for n in [s.name for s in pipe.stages]
                if n in set(pipe.downstream("phase1_full")) | set(pipe.downstream("phase1_ct"))]
    stale = [s.name for s in plan(pipe, lock, root) if s.stale]
    assert stale == expected and "collect_hq" not in stale and "eval_main" in stale
    # an execution parameter: only the reports that read it
    train.write_text(train.read_text().replace("epochs_refine: 11", "epochs_refine: 10"))
    sampler = root / "params/policy_sampler.yaml"
    sampler.write_text(sampler.read_text().replace("max_resamples: 2", "max_resamples: 3"))
    assert [s.name for s in plan(pipe, lock, root) if s.stale] == ["eval_main", "eval_push"]
