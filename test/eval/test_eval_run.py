"""`physreflect eval` end to end, in-process, on the committed models: files, consistency, resume, pairing.

2 tasks x (2 variants + expert) x 3 episodes with a 12-step cap: seconds, not minutes.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from physreflect_ros.cli.main import main
from physreflect_ros.eval.records import read_episodes, record_key
from physreflect_ros.eval.stats import wilson_interval

ROOT = Path(__file__).resolve().parents[2]
MODELS = ROOT / "models"
TASKS = "drawer_cycle,shelf_insert"
VARIANTS = "base,full"
N_EPISODES = 3
N_JOBS = 2 * 3 * N_EPISODES  # tasks x (variants + expert) x episodes
# fields that legitimately differ between two runs of the same job
TIMING = ("wall_s", "decision_ms", "finished_at", "pid")


def _argv(out: Path, *extra: str, tasks: str = TASKS, variants: str = VARIANTS, episodes: int = N_EPISODES,
          max_steps: int = 12) -> list[str]:
    return ["eval", "--tasks", tasks, "--variants", variants, "--episodes", str(episodes), "--seeds", "1000",
            "--max-steps", str(max_steps), "--models", str(MODELS), "--out", str(out), "--no-progress", *extra]


def _same_episode(a: dict, b: dict) -> dict:
    return {k: v for k, v in a.items() if k not in TIMING and v != b.get(k)}


@pytest.fixture(scope="module")
def tiny_eval(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not (MODELS / "full" / "checkpoint.pt").is_file():
        pytest.skip("the committed models/full checkpoint is missing")
    out = tmp_path_factory.mktemp("eval") / "tiny"
    assert main(_argv(out)) == 0
    return out


def _records(out: Path) -> list[dict]:
    got = read_episodes(out / "episodes.jsonl")
    assert got.bad_lines == 0 and got.duplicates == 0
    return got.records


def test_every_output_file_is_written(tiny_eval: Path) -> None:
    for name in ("episodes.jsonl", "config.json", "sessions.jsonl", "results.json", "report.md", "success.csv",
                 "vs_base.csv", "vs_full.csv", "stages.csv", "counts.csv", "questions.csv", "success_by_task.png",
                 "stage_success.png", "energy_hist.png", "discrepancy_hist.png"):
        p = tiny_eval / name
        have = sorted(x.name for x in tiny_eval.iterdir())
        assert p.is_file() and p.stat().st_size > 0, f"{name} missing or empty in {have}"
    assert (tiny_eval / "success_by_task.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_results_json_is_consistent_with_the_episode_log(tiny_eval: Path) -> None:
    recs = _records(tiny_eval)
    assert len(recs) == N_JOBS
    doc = json.loads((tiny_eval / "results.json").read_text())
    res = doc["results"]
    assert res["n_records"] == N_JOBS and not res["incomplete_cells"]
    assert sorted(map(tuple, doc["episode_keys"])) == sorted(record_key(r) for r in recs)
    for v in ("base", "full", "expert"):
        for t in TASKS.split(","):
            cell = [r for r in recs if r["task"] == t and r["variant"] == v]
            assert res["success"][v][t]["n"] == len(cell) == N_EPISODES
            assert res["success"][v][t]["successes"] == sum(r["success"] for r in cell)
            for s, row in enumerate(res["stages"][v][t]):
                assert row["successes"] == sum(r["stages_done"][s] for r in cell), (v, t, s)
            c = res["counts"][v][t]
            assert c["resamples"]["mean"] == pytest.approx(sum(r["resamples"] for r in cell) / len(cell))
    # the command and the settings are recorded
    assert doc["command"].startswith("physreflect eval --tasks drawer_cycle,shelf_insert --variants base,full")
    assert doc["config"]["seeds"] == [1000] and doc["machine"]["cpu_count"] >= 1
    report = (tiny_eval / "report.md").read_text()
    assert doc["command"] in report and "Does the combination improve overall task success?" in report


def test_csv_values_equal_recomputed_wilson_intervals(tiny_eval: Path) -> None:
    recs = _records(tiny_eval)
    with (tiny_eval / "success.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["ci_method"] == "wilson" and r["task"] != "pooled"]
    assert len(rows) == 2 * 3
    for row in rows:
        cell = [r for r in recs if r["task"] == row["task"] and r["variant"] == row["variant"]]
        k, n = sum(r["success"] for r in cell), len(cell)
        lo, hi = wilson_interval(k, n)
        assert (int(row["successes"]), int(row["episodes"])) == (k, n)
        assert float(row["rate"]) == k / n
        assert (float(row["ci_lo"]), float(row["ci_hi"])) == pytest.approx((lo, hi), abs=1e-12)
    with (tiny_eval / "stages.csv").open() as f:
        for row in csv.DictReader(f):
            cell = [r for r in recs if r["task"] == row["task"] and r["variant"] == row["variant"]]
            k = sum(r["stages_done"][int(row["stage"])] for r in cell)
            assert int(row["successes"]) == k
            assert (float(row["ci_lo"]), float(row["ci_hi"])) == pytest.approx(wilson_interval(k, len(cell)))
    with (tiny_eval / "vs_base.csv").open() as f:
        for row in csv.DictReader(f):
            if row["task"] == "average":
                continue
            rate = sum(r["success"] for r in recs if r["task"] == row["task"] and r["variant"] == row["variant"])
            base = sum(r["success"] for r in recs if r["task"] == row["task"] and r["variant"] == "base")
            assert float(row["diff"]) == pytest.approx((rate - base) / N_EPISODES)
            assert float(row["ci_lo"]) <= float(row["diff"]) <= float(row["ci_hi"])


def test_paired_seeds_are_identical_across_variants(tiny_eval: Path) -> None:
    recs = _records(tiny_eval)
    by_pair: dict[tuple, list[dict]] = {}
    for r in recs:
        by_pair.setdefault((r["task"], r["seed"], r["episode"]), []).append(r)
    assert len(by_pair) == 2 * N_EPISODES
    for pair, rs in by_pair.items():
        assert sorted(r["variant"] for r in rs) == ["base", "expert", "full"], pair
        assert len({r["sim_seed"] for r in rs}) == 1, f"{pair}: sim seeds differ: {[r['sim_seed'] for r in rs]}"
        assert len({r["instruction"] for r in rs}) == 1, pair
    # and different episodes are different scenes
    assert len({rs[0]["sim_seed"] for rs in by_pair.values()}) == len(by_pair)


def test_per_step_fields_are_consistent_with_the_counts(tiny_eval: Path) -> None:
    for r in _records(tiny_eval):
        ps = r["per_step"]
        assert all(len(v) == r["steps"] for v in ps.values()), r["variant"]
        assert sum(ps["discrepancy"]) == r["discrepancies"]
        assert sum(ps["reflection"]) == r["reflections"]
        assert sum(a - 1 for a in ps["attempts"]) == r["resamples"]
        if r["variant"] == "base":
            assert r["reflections"] == 0 and r["resamples"] == 0 and r["scored_steps"] == r["steps"]
        if r["variant"] == "expert":
            assert r["scored_steps"] == 0 and all(e is None for e in ps["energy"])


def test_resume_runs_only_the_missing_jobs_and_reproduces_them(tiny_eval: Path, tmp_path: Path) -> None:
    out = tmp_path / "resumed"
    shutil.copytree(tiny_eval, out)
    lines = (out / "episodes.jsonl").read_text().splitlines(keepends=True)
    kept = 7
    # a run killed mid-write: 7 whole records and half of the eighth, no newline
    (out / "episodes.jsonl").write_text("".join(lines[:kept]) + lines[kept][: len(lines[kept]) // 2])
    assert main(_argv(out)) == 0
    session = json.loads((out / "sessions.jsonl").read_text().splitlines()[-1])
    assert (session["skipped"], session["run"]) == (kept, N_JOBS - kept)
    new_lines = (out / "episodes.jsonl").read_text().splitlines(keepends=True)
    assert new_lines[:kept] == lines[:kept], "resume must not rewrite finished records"
    recs = _records(out)
    assert len(recs) == N_JOBS
    before = {record_key(r): r for r in _records(tiny_eval)}
    for r in recs:
        diff = _same_episode(r, before[record_key(r)])
        assert not diff, f"{record_key(r)} differs after resume: {sorted(diff)}"
    # a complete folder: a rerun runs nothing
    assert main(_argv(out)) == 0
    session = json.loads((out / "sessions.jsonl").read_text().splitlines()[-1])
    assert (session["skipped"], session["run"]) == (N_JOBS, 0)


def test_a_record_cut_just_before_its_newline_runs_again(tiny_eval: Path, tmp_path: Path) -> None:
    out = tmp_path / "cut"
    shutil.copytree(tiny_eval, out)
    lines = (out / "episodes.jsonl").read_text().splitlines(keepends=True)
    (out / "episodes.jsonl").write_text("".join(lines[:-1]) + lines[-1].rstrip("\n"))
    assert main(_argv(out, "--no-plots")) == 0
    session = json.loads((out / "sessions.jsonl").read_text().splitlines()[-1])
    assert (session["skipped"], session["run"]) == (N_JOBS - 1, 1)
    assert len(_records(out)) == N_JOBS


def test_resume_refuses_other_settings(tiny_eval: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "other"
    shutil.copytree(tiny_eval, out)
    assert main(_argv(out, max_steps=13)) == 2
    err = capsys.readouterr().err
    assert "max_steps: 12 there, 13 now" in err, err


def test_report_only_rewrites_from_the_log(tiny_eval: Path, tmp_path: Path) -> None:
    out = tmp_path / "again"
    shutil.copytree(tiny_eval, out)
    (out / "report.md").unlink()
    (out / "success.csv").unlink()
    assert main([*_argv(out), "--report-only", "--no-plots"]) == 0
    assert (out / "report.md").is_file()
    assert (out / "success.csv").read_text() == (tiny_eval / "success.csv").read_text()


@pytest.mark.parametrize(("flag", "value", "needle"), [
    ("--tasks", "drawer_cycle,juggling", "unknown task 'juggling'"),
    ("--variants", "full,turbo", "unknown variant 'turbo'"),
    ("--seeds", "10,x", "--seeds must be"),
    ("--episodes", "0", "episodes must be >= 1"),
])
def test_bad_arguments_exit_2_with_a_clear_message(tmp_path: Path, capsys: pytest.CaptureFixture[str], flag: str,
                                                   value: str, needle: str) -> None:
    argv = _argv(tmp_path / "bad")
    argv[argv.index(flag) + 1] = value
    assert main(argv) == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "bad" / "episodes.jsonl").exists()


def test_graph_mode_needs_one_worker(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*_argv(tmp_path / "g"), "--graph", "--workers", "2"]) == 2
    assert "--workers must be 1" in capsys.readouterr().err


def test_graph_mode_runs_the_expert_in_process_first_and_launches_only_policy_jobs(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from physreflect_ros.eval import graph_mode, runner
    from physreflect_ros.eval.errors import EvalError
    from physreflect_ros.eval.records import EXPERT, Job

    if not (MODELS / "full" / "checkpoint.pt").is_file():
        pytest.skip("the committed models/full checkpoint is missing")
    calls: list[tuple[str, list[str]]] = []

    def fake_record(job: Job) -> dict:
        return {"task": job.task, "variant": job.variant, "seed": job.seed, "episode": job.episode}

    def fake_run_job(job: Job, _cfg_d: dict) -> dict:
        calls.append(("in_process", [job.variant]))
        return fake_record(job)

    def fake_graph(jobs: list[Job], _cfg: object, emit: Callable[[dict], None], _log: object) -> None:
        calls.append(("graph", [j.variant for j in jobs]))
        for j in jobs:
            emit(fake_record(j))

    real_graph = graph_mode.run_graph_jobs
    monkeypatch.setattr(runner, "run_job", fake_run_job)
    monkeypatch.setattr(graph_mode, "run_graph_jobs", fake_graph)
    cfg = runner.EvalConfig(tasks=("drawer_cycle",), variants=("base", "full"), episodes=2, out=tmp_path / "g",
                            models=MODELS, mode="graph")
    out = runner.run_eval(cfg, progress=False)
    assert calls == [("in_process", [EXPERT]), ("in_process", [EXPERT]), ("graph", ["base", "full", "base", "full"])]
    assert out.n_run == 6 and len(out.records) == 6
    with pytest.raises(EvalError, match="expert row has no graph"):
        real_graph([Job("drawer_cycle", EXPERT, 1000, 0)], cfg, lambda r: None, print)


def test_json_summary(tiny_eval: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "json"
    shutil.copytree(tiny_eval, out)
    capsys.readouterr()
    assert main([*_argv(out), "--json", "--no-plots"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert set(summary["success"]) == {"base", "full", "expert"}
    assert summary["vs_base"]["full"]["verdict"] in ("higher", "lower", "not significant", "undetermined")
    assert summary["timing"]["full"]["episodes"] == 2 * N_EPISODES


def test_two_spawned_workers_give_the_same_records(tiny_eval: Path, tmp_path: Path) -> None:
    out = tmp_path / "workers"
    assert main(_argv(out, "--workers", "2", "--no-expert", "--no-plots", tasks="drawer_cycle", variants="full",
                      episodes=2)) == 0
    before = {record_key(r): r for r in _records(tiny_eval)}
    recs = _records(out)
    assert len(recs) == 2
    assert os.getpid() not in {r["pid"] for r in recs}, "the jobs ran in this process, not in the workers"
    for r in recs:
        diff = _same_episode(r, before[record_key(r)])
        assert not diff, f"{record_key(r)} differs between a worker and the main process: {sorted(diff)}"
