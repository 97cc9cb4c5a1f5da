"""The reproduce pipeline: declaration checks, staleness by content, restore of uncommitted inputs, resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from physreflect_ros.core.errors import ConfigError
from physreflect_ros.pipeline import spec
from physreflect_ros.pipeline.plan import check_committed, plan, read_lock
from physreflect_ros.pipeline.run import StageFailed, reproduce

ROOT = Path(__file__).resolve().parents[1]
TOY = {
    "version": 1,
    "ignore": ["episodes.jsonl"],
    "stages": [
        {"name": "collect", "cmd": "physreflect collect --out data/a", "local": ["data/a"]},
        {"name": "train", "cmd": "physreflect train --in data/a --out models/b", "deps": ["data/a"],
         "params": ["params/p.yaml"], "outs": ["models/b"]},
        {"name": "evaluate", "cmd": "physreflect eval --in models/b/w.txt --out results/c",
         "deps": ["models/b/w.txt"], "outs": ["results/c"]},
    ],
}


class FakeRunner:
    """Writes each stage's outputs from its inputs' content, as a deterministic command would."""

    def __init__(self, fail: set[str] | None = None) -> None:
        self.calls: list[str] = []
        self.fail = fail or set()

    def __call__(self, argv: list[str], root: Path) -> int:
        verb = argv[3]
        self.calls.append(verb)
        if verb in self.fail:
            (root / "models/b").mkdir(parents=True, exist_ok=True)
            (root / "models/b/partial.txt").write_text("half\n")
            return 1
        if verb == "collect":
            (root / "data/a").mkdir(parents=True, exist_ok=True)
            (root / "data/a/x.bin").write_text("data\n")
        elif verb == "train":
            p = yaml.safe_load((root / "params/p.yaml").read_text())
            (root / "models/b").mkdir(parents=True, exist_ok=True)
            (root / "models/b/w.txt").write_text((root / "data/a/x.bin").read_text() + f"lr={p['lr']}\n")
        elif verb == "eval":
            (root / "results/c").mkdir(parents=True, exist_ok=True)
            (root / "results/c/report.md").write_text("from " + (root / "models/b/w.txt").read_text())
            (root / "results/c/episodes.jsonl").write_text("{}\n")  # ignored: not committed
        return 0


def _repo(tmp_path: Path) -> tuple[spec.Pipeline, Path]:
    (tmp_path / "params").mkdir()
    (tmp_path / "params/p.yaml").write_text("# the learning rate\nlr: 0.1\n")
    return spec.parse(TOY, "toy"), tmp_path


def _stale(pipe: spec.Pipeline, root: Path, **kw) -> list[str]:
    return [s.name for s in plan(pipe, read_lock(root / "lock.json"), root, **kw) if s.runs]


def test_declaration_errors_name_the_problem() -> None:
    bad = json.loads(json.dumps(TOY))
    bad["stages"][1]["name"] = "collect"
    with pytest.raises(ConfigError, match="duplicate stage name"):
        spec.parse(bad)
    bad = json.loads(json.dumps(TOY))
    bad["stages"][2]["outs"] = ["models/b/sub"]
    with pytest.raises(ConfigError, match="overlaps models/b"):
        spec.parse(bad)
    bad = json.loads(json.dumps(TOY))
    bad["stages"].reverse()
    with pytest.raises(ConfigError, match="later stage"):
        spec.parse(bad)
    bad = json.loads(json.dumps(TOY))
    bad["stages"][0]["cmd"] = "rm -rf /"
    with pytest.raises(ConfigError, match="must be a physreflect command"):
        spec.parse(bad)
    bad = json.loads(json.dumps(TOY))
    bad["stages"][0]["outputs"] = ["x"]
    with pytest.raises(ConfigError, match="unknown key"):
        spec.parse(bad)
    bad = json.loads(json.dumps(TOY))
    bad["stages"][0]["local"] = ["../outside"]
    with pytest.raises(ConfigError, match="without '\\.\\.'"):
        spec.parse(bad)


def test_stages_skip_when_unchanged_and_rerun_downstream_of_a_change(tmp_path: Path) -> None:
    pipe, root = _repo(tmp_path)
    run = FakeRunner()
    lines: list[str] = []
    assert reproduce(pipe, root, Path("lock.json"), runner=run, echo=lines.append) == 0
    assert run.calls == ["collect", "train", "eval"]
    assert _stale(pipe, root) == []
    lock = read_lock(root / "lock.json")
    rec = lock["stages"]["evaluate"]
    assert set(rec["outs"]["results/c"]["files"]) == {"results/c/report.md"}  # episodes.jsonl ignored
    assert rec["wall_s"] >= 0 and rec["code"] and rec["deps"]["models/b/w.txt"]
    # a comment is not a parameter
    (root / "params/p.yaml").write_text("lr: 0.1  # same value\n")
    assert _stale(pipe, root) == []
    # a parameter: its stage and everything downstream, nothing upstream
    (root / "params/p.yaml").write_text("lr: 0.2\n")
    assert _stale(pipe, root) == ["train", "evaluate"]
    st = {s.name: s for s in plan(pipe, read_lock(root / "lock.json"), root)}
    assert st["train"].reasons == ["params/p.yaml changed"] and st["evaluate"].reasons == ["upstream train reruns"]
    run.calls.clear()
    assert reproduce(pipe, root, Path("lock.json"), runner=run, echo=lines.append) == 0
    assert run.calls == ["train", "eval"]
    assert "lr=0.2" in (root / "results/c/report.md").read_text()
    # a hand-edited committed output is stale, and check_committed (the CI test) says so
    (root / "results/c/report.md").write_text("typed by hand\n")
    problems = check_committed(pipe, read_lock(root / "lock.json"), root)
    assert len(problems) == 1 and "evaluate" in problems[0] and "results/c differs" in problems[0]


def test_a_fresh_clone_without_local_data_is_up_to_date_and_restores_it_when_needed(tmp_path: Path) -> None:
    pipe, root = _repo(tmp_path)
    run = FakeRunner()
    reproduce(pipe, root, Path("lock.json"), runner=run, echo=lambda s: None)
    import shutil

    shutil.rmtree(root / "data")  # not committed: absent on a clone
    assert _stale(pipe, root) == []
    assert check_committed(pipe, read_lock(root / "lock.json"), root) == []
    # the evaluation alone needs nothing uncommitted
    assert _stale(pipe, root, force=("evaluate",)) == ["evaluate"]
    # training again needs data/a: its producer runs first, to restore it
    st = plan(pipe, read_lock(root / "lock.json"), root, force=("train",))
    assert [s.name for s in st if s.runs] == ["collect", "train", "evaluate"]
    assert st[0].restore == ["data/a"] and not st[0].stale
    run.calls.clear()
    reproduce(pipe, root, Path("lock.json"), runner=run, force=("train",), echo=lambda s: None)
    # train's output came out identical, so the evaluation was left alone after the re-plan
    assert run.calls == ["collect", "train"]


def test_an_interrupted_stage_resumes_and_a_changed_one_starts_clean(tmp_path: Path) -> None:
    pipe, root = _repo(tmp_path)
    with pytest.raises(StageFailed, match="stage train failed"):
        reproduce(pipe, root, Path("lock.json"), runner=FakeRunner(fail={"train"}), echo=lambda s: None)
    assert (root / "models/b/partial.txt").exists()  # kept for the command's own resume
    assert "train" not in read_lock(root / "lock.json")["stages"]
    reproduce(pipe, root, Path("lock.json"), runner=FakeRunner(), echo=lambda s: None)
    lock = read_lock(root / "lock.json")
    assert lock["stages"]["train"]["resumed"] is True
    assert (root / "models/b/partial.txt").exists()
    # after a parameter change the stage's old outputs are removed before it runs
    (root / "params/p.yaml").write_text("lr: 0.3\n")
    reproduce(pipe, root, Path("lock.json"), runner=FakeRunner(), echo=lambda s: None)
    assert not (root / "models/b/partial.txt").exists()
    assert read_lock(root / "lock.json")["stages"]["train"]["resumed"] is False


def test_a_corrupt_lock_is_refused_by_name(tmp_path: Path) -> None:
    (tmp_path / "lock.json").write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        read_lock(tmp_path / "lock.json")


def test_the_declared_pipeline_parses_and_covers_every_committed_artifact() -> None:
    pipe = spec.load(ROOT / spec.DEFAULT_SPEC)
    names = [s.name for s in pipe.stages]
    assert names[0] == "collect_hq" and "phase1_full" in names and names[-1] == "eval_push"
    assert pipe.downstream("phase1_ct") == ["phase1_ct", "calibrate_policy", "collect_failures_none",
                                            "collect_failures_push", "replay_failures", "phase2", "eval_main",
                                            "eval_push"]
    written = {w for s in pipe.stages for w in s.outs}
    for folder in ("models", "results"):
        for p in sorted((ROOT / folder).iterdir()):
            if p.name == "README.md":
                continue
            assert str(p.relative_to(ROOT)) in written, f"{p} is committed but no stage of {spec.DEFAULT_SPEC} makes it"


def test_a_rebuilt_checkpoint_is_judged_by_what_it_computes_with(tmp_path: Path) -> None:
    import torch

    from physreflect_ros.pipeline.compare import checkpoint_differences

    src = ROOT / "models/full/checkpoint.pt"
    ck = torch.load(src, weights_only=True)
    ck["metrics"]["wall_s"] = {"train": 1.0}  # how long it took is not the model
    torch.save(ck, tmp_path / "same.pt")
    assert checkpoint_differences(src, tmp_path / "same.pt") == []
    name = next(iter(ck["forward_state"]))
    ck["forward_state"][name] = ck["forward_state"][name].clone()
    ck["forward_state"][name].view(-1)[0] += 1e-7  # one weight, one ulp-ish: a different model
    ck["tau_e"] = float(ck["tau_e"]) * 2
    torch.save(ck, tmp_path / "other.pt")
    assert checkpoint_differences(src, tmp_path / "other.pt") == [f"forward_state.{name}", "tau_e"]


def test_a_retired_option_at_its_fixed_value_is_not_a_parameter(tmp_path: Path) -> None:
    from physreflect_ros.pipeline.hashing import params_sha256

    (tmp_path / "a.yaml").write_text("phase1:\n  seed: 0\n  lr: 0.001\n")
    (tmp_path / "b.yaml").write_text("phase1:\n  lr: 0.001  # same\n  seed: 0\n  lr_decay: none\n")
    (tmp_path / "c.yaml").write_text("phase1:\n  seed: 0\n  lr: 0.001\n  lr_decay: cosine\n")
    assert params_sha256(tmp_path / "a.yaml") == params_sha256(tmp_path / "b.yaml")
    assert params_sha256(tmp_path / "a.yaml") != params_sha256(tmp_path / "c.yaml")
