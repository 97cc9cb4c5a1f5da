"""`physreflect train phase1 | eval | rollout` on bags: a tiny end-to-end run (seconds)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from physreflect_ros.cli.main import main
from physreflect_ros.core.checkpoint import load_checkpoint
from physreflect_ros.sim.perception import STATE_SPEC

TINY = """phase1:
  epochs_joint: 1
  epochs_refine: 1
  epochs_align: 1
  align_steps_per_epoch: 2
  hidden: [16, 16]
  policy_hidden: [16, 16]
  n_components: 2
  text_dim: 8
  holdout_fraction: 0.34
"""


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("train")
    for kind, n in (("hq", 3), ("mix", 2)):
        assert main(["collect", "--task", "shelf_insert", "--kind", kind, "--episodes", str(n),
                     "--out", str(root / kind), "--no-progress"]) == 0
    (root / "tiny.yaml").write_text(TINY)
    models = root / "models"
    for extra, name in (([], "full"), (["--ct"], "ct")):
        assert main(["train", "phase1", "--mix", str(root / "mix"), str(root / "hq"), "--hq", str(root / "hq"),
                     "--config", str(root / "tiny.yaml"), "--out", str(models / name), "--threads", "1",
                     "--no-progress", *extra]) == 0
    return models


def test_phase1_from_bags_writes_checkpoint_eval_set_and_metrics(trained: Path) -> None:
    full = trained / "full"
    for f in ("checkpoint.pt", "metrics.json", "loss_curves.png", "eval_set.npz"):
        assert (full / f).is_file(), f
    raw = torch.load(full / "checkpoint.pt", weights_only=True)
    assert raw["variant"] == "full" and raw["state_digest"] == STATE_SPEC.digest
    b = load_checkpoint(trained / "ct" / "checkpoint.pt", STATE_SPEC, expected_variant="ct")
    assert b.tau_delta is not None and b.tau_delta.scale is not None and b.tau_e > 0
    assert b.config["lambda_cyc"] == 0.0
    m = json.loads((full / "metrics.json").read_text())
    assert "eval" in m and "auroc" in m["eval"] and m["wall_s"]["train"] > 0


def test_eval_json_is_flat_with_required_keys(trained: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    assert main(["train", "eval", "--model", str(trained / "full"), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    for k in ("forward_mse", "inverse_mse", "cycle_error", "auroc", "false_accept_rate", "tau_e"):
        assert isinstance(ev[k], float), k
    assert all(not isinstance(v, dict | list) for v in ev.values())
    assert 0.0 <= ev["auroc"] <= 1.0 and ev["n_infeasible"] > 0
    assert main(["train", "eval", "--model", str(trained / "missing")]) == 1


def test_rollout_cli_reports_per_task_success(trained: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    assert main(["train", "rollout", "--model-dir", str(trained), "--variant", "base", "--task", "shelf_insert",
                 "--episodes", "1", "--json", "--no-progress"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["tasks"]["shelf_insert"]["episodes"] == 1 and 0.0 <= out["success_rate"] <= 1.0


def test_calibrate_raises_tau_delta_for_noisy_runs_and_keeps_weights(
    trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from physreflect_ros.bag.dataset import load_dataset
    from physreflect_ros.core.calibration import flagged_fraction, one_step_discrepancies

    noisy = tmp_path / "noisy"
    assert main(["collect", "--task", "shelf_insert", "--kind", "hq", "--episodes", "2", "--seed", "5",
                 "--disturbances", "strong_noise", "--out", str(noisy), "--no-progress"]) == 0
    out = tmp_path / "cal"
    capsys.readouterr()
    assert main(["train", "calibrate", "--model", str(trained / "full"), "--data", str(noisy), "--out", str(out),
                 "--all-episodes"]) == 0
    assert "steps flagged" in capsys.readouterr().out
    old = load_checkpoint(trained / "full" / "checkpoint.pt")
    new = load_checkpoint(out / "checkpoint.pt")
    assert old.tau_delta is not None and new.tau_delta is not None
    assert new.tau_delta.scale == old.tau_delta.scale and new.tau_e == old.tau_e
    assert all(torch.equal(new.forward_state[k], v) for k, v in old.forward_state.items())
    # independently: the recalibrated tolerance flags few steps of its own data and the noise-free one
    # many (the sensor noise alone trips it). Not <= 5%: on two episodes the stage block's discrepancy is
    # 0 except at the few stage changes, so its quantile is 0 and those steps stay flagged
    data, _ = load_dataset([noisy], STATE_SPEC)
    disc = one_step_discrepancies(new.build_forward(), data.states, data.actions, data.next_states)
    after = flagged_fraction(new.tau_delta, STATE_SPEC, disc)
    assert after <= 0.15
    assert flagged_fraction(old.tau_delta, STATE_SPEC, disc) > 0.5
    meta = json.loads((out / "metrics.json").read_text())["tau_delta_calibration"]
    assert meta["transitions"] == len(data) and meta["flagged_after"] == pytest.approx(after)
    final = json.loads((out / "metrics.json").read_text())["final"]["tau_delta"]
    assert final["global"] == pytest.approx(new.tau_delta.global_) == new.metrics["final"]["tau_delta"]["global"]
    assert (out / "eval_set.npz").is_file()  # the rest of the model dir travels with it
    assert main(["train", "calibrate", "--model", str(tmp_path / "missing"), "--data", str(noisy),
                 "--out", str(tmp_path / "x")]) == 1


def test_candidate_set_and_eval_compare(
    trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import numpy as np

    from physreflect_ros.sim.infeasible import CandidateSet

    hq = trained.parent / "hq"
    out = tmp_path / "cands.npz"
    assert main(["train", "candidate-set", "--model", str(trained / "full"), "--hq", str(hq), "--out", str(out),
                 "--k", "3", "--stride", "6", "--no-progress"]) == 0
    cs = CandidateSet.load(out)
    n = cs.meta["states"] * 3
    assert cs.states.shape == (n, STATE_SPEC.dim) and cs.segments.shape == (n, 8, 7) and cs.infeasible.shape == (n,)
    assert cs.meta["infeasible"] == int(cs.infeasible.sum()) and set(cs.tasks.tolist()) == {"shelf_insert"}
    assert np.all((cs.reasons != "") == cs.infeasible)
    capsys.readouterr()
    assert main(["train", "eval", "--model", str(trained / "full"), "--compare", str(trained / "ct"),
                 "--bootstrap", "50", "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["compare_evalset_auroc_a"] == pytest.approx(ev["auroc"])
    lo, d, hi = (ev[f"compare_evalset_auroc_diff{x}"] for x in ("_lo", "", "_hi"))
    assert lo <= d <= hi
    assert main(["train", "eval", "--model", str(trained / "full"), "--compare", str(tmp_path / "none")]) == 1
    # --candidates: a set with both classes (labels flipped on a copy of the sampled one) gives its keys
    y = cs.infeasible.copy()
    y[: max(1, len(y) // 3)] = True
    y[-1] = False
    CandidateSet(cs.states, cs.segments, y, cs.reasons, cs.tasks, cs.meta).save(tmp_path / "both.npz")
    capsys.readouterr()
    assert main(["train", "eval", "--model", str(trained / "full"), "--candidates", str(tmp_path / "both.npz"),
                 "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["candidates_n_infeasible"] == y.sum() and ev["candidates_n_feasible"] == (~y).sum()
    assert 0.0 <= ev["candidates_auroc"] <= 1.0 and 0.0 <= ev["candidates_false_accept"] <= 1.0
    one_class = CandidateSet(cs.states, cs.segments, np.zeros_like(y), cs.reasons, cs.tasks, cs.meta)
    one_class.save(tmp_path / "one.npz")
    assert main(["train", "eval", "--model", str(trained / "full"), "--candidates", str(tmp_path / "one.npz")]) == 1
    with pytest.raises(SystemExit):
        main(["train", "eval", "--model", str(trained / "full"), "--compare", str(trained / "ct"), "--bootstrap", "0"])


def test_phase1_set_overrides_a_config_key_and_names_bad_ones(
    trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = trained.parent
    args = ["train", "phase1", "--mix", str(root / "mix"), "--hq", str(root / "hq"),
            "--config", str(root / "tiny.yaml"), "--threads", "1", "--no-progress", "--no-eval-set"]
    out = tmp_path / "fine"
    assert main([*args, "--out", str(out), "--set", "policy_fine_scale=0.05", "--set", "epochs_refine=0"]) == 0
    b = load_checkpoint(out / "checkpoint.pt", STATE_SPEC)
    assert b.policy_config.fine_scale == 0.05 and b.config["epochs_refine"] == 0
    assert b.config["epochs_joint"] == 1  # the --config file still applies
    capsys.readouterr()
    # a retired option is refused by name at any value but the one the code always uses
    assert main([*args, "--out", str(tmp_path / "bern"), "--set", "policy_gripper_head=bernoulli"]) != 0
    assert "Phase1Config.policy_gripper_head = 'bernoulli' was retired" in capsys.readouterr().err
    assert main([*args, "--out", str(tmp_path / "x"), "--set", "epochs_joint"]) != 0
    assert "--set expects KEY=VALUE, got 'epochs_joint'" in capsys.readouterr().err
    assert main([*args, "--out", str(tmp_path / "y"), "--set", "no_such_key=1"]) != 0
    assert "unknown Phase1Config keys ['no_such_key']" in capsys.readouterr().err


def test_calibrate_policy_and_refit_on_the_committed_models(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`train calibrate-policy` fits the thresholds (weights unchanged); `train refit` moves F and G only."""
    models = Path(__file__).resolve().parents[1] / "models"
    if not (models / "ct" / "checkpoint.pt").is_file():
        pytest.skip("the committed models are missing")
    out, steps = tmp_path / "cal", tmp_path / "steps.npz"
    assert main(["train", "calibrate-policy", "--models", str(models), "--tasks", "table_busy,shelf_insert",
                 "--seeds", "11", "--episodes", "4", "--out", str(out), "--save-steps", str(steps), "--json"]) == 0
    reports = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for kind in ("full", "ct"):
        old, new = load_checkpoint(models / kind / "checkpoint.pt"), load_checkpoint(out / kind / "checkpoint.pt")
        assert new.tau_e == pytest.approx(reports[kind]["tau_e"]) and new.tau_delta is not None
        assert "task" not in new.tau_delta.per_block, "the task never changes: its block is not tested"
        assert all(torch.equal(old.forward_state[k], new.forward_state[k]) for k in old.forward_state)
        assert json.loads((out / kind / "metrics.json").read_text())["policy_calibration"]["episodes"] == 8
        assert (out / kind / "eval_set.npz").is_file() == (models / kind / "eval_set.npz").is_file()
    assert steps.is_file()
    refit = tmp_path / "refit"
    assert main(["train", "refit", "--models", str(out), "--data", str(steps), "--epochs", "1",
                 "--out", str(refit)]) == 0
    a, b = load_checkpoint(out / "full" / "checkpoint.pt"), load_checkpoint(refit / "full" / "checkpoint.pt")
    assert any(not torch.equal(a.forward_state[k], b.forward_state[k]) for k in a.forward_state)
    assert a.policy_state is not None and b.policy_state is not None
    assert all(torch.equal(a.policy_state[k], b.policy_state[k]) for k in a.policy_state)
    assert main(["train", "calibrate-policy", "--seeds", "x", "--out", str(tmp_path / "y")]) == 2
    assert main(["train", "refit", "--data", str(tmp_path / "absent.npz"), "--out", str(tmp_path / "z")]) == 2


def test_phase1_guided_corrections_join_the_policy_batches(
    trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--guided takes D_ref files (two are concatenated) and refuses a file that is not one, by name."""
    import numpy as np

    from physreflect_ros.bag.dataset import load_dataset
    from physreflect_ros.core.corrective import DRef

    root = trained.parent
    hq, _ = load_dataset([root / "hq"], STATE_SPEC)
    files = []
    for i, rows in enumerate((np.arange(0, 20), np.arange(20, 30))):
        seg = np.zeros((rows.size, 8, 7), dtype=np.float32)
        d = DRef(hq.states[rows], hq.actions[rows], np.zeros_like(hq.states[rows]),
                 ["insert the block into the shelf"] * rows.size, ["regrasp"] * rows.size, seg,
                 np.array(["ep0"] * rows.size), rows.astype(np.int64), STATE_SPEC.digest)
        files.append(tmp_path / f"d_ref{i}.npz")
        d.save_npz(files[-1])
    args = ["train", "phase1", "--mix", str(root / "mix"), "--hq", str(root / "hq"),
            "--config", str(root / "tiny.yaml"), "--threads", "1", "--no-progress", "--no-eval-set"]
    capsys.readouterr()
    assert main([*args, "--out", str(tmp_path / "g"), "--guided", *map(str, files), "--set", "guided_share=0.2"]) == 0
    out = capsys.readouterr().out
    assert "guided: 30" in out and "guided corrections: 30 rows, 20% of each policy batch" in out
    assert load_checkpoint(tmp_path / "g" / "checkpoint.pt", STATE_SPEC).config["guided_share"] == 0.2
    np.savez(tmp_path / "junk.npz", x=np.zeros(3))
    assert main([*args, "--out", str(tmp_path / "j"), "--guided", str(tmp_path / "junk.npz")]) == 1
    assert "is not a D_ref file" in capsys.readouterr().err
