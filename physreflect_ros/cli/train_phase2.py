"""`physreflect train phase2` and `train phase2-eval` (Algorithm 1, Phase II; added to `train` by cli/train.py).

phase2: D_fail (from `physreflect replay`) -> teacher labels g -> corrective actions a_succ in the
restored simulator (D_ref, core.corrective) -> R_omega (L_text) and the guidance-conditioned
policy (L_act) trained jointly (core.phase2_training). OUT gets reflector.pt, policy.pt, d_ref.npz,
metrics.json and loss_curves.png; `eval --reflector OUT` and the nodes' `reflector:=learned
reflector_path:=OUT` use them.

phase2-eval: paired episodes (physreflect_ros.eval) of full (learned reflector + guidance-conditioned
policy) against no_reflection (plain resampling), by default under strong disturbances, and the
recovery after a detected discrepancy of both, with episode counts and a paired bootstrap CI.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from physreflect_ros.cli.levels import LEVEL_NAMES

DISTURB_KEY = "physreflect.collect"


def add_parsers(sub: Any) -> None:
    """Add `phase2` and `phase2-eval` under `train`."""
    p = sub.add_parser(
        "phase2", help="Phase II: teacher-labelled D_fail -> D_ref -> reflector (L_text) + guided policy (L_act)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--d-fail", required=True, type=Path, help="D_fail folder written by `physreflect replay`")
    p.add_argument("--teacher", choices=("physics", "llm"), default="physics",
                   help="who labels g: the physics teacher (privileged sim diagnostics, default) or an "
                        "OpenAI-compatible endpoint (PHYSREFLECT_LLM_BASE_URL / _MODEL / _API_KEY)")
    p.add_argument("--models", type=Path, default=Path("models"), help="folder with full/ (default models)")
    p.add_argument("--out", type=Path, default=Path("models/reflector"),
                   help="output folder (default models/reflector)")
    p.add_argument("--d-ref", type=Path, default=None, help="reuse a D_ref .npz instead of searching corrections")
    p.add_argument("--corrections", type=int, default=400,
                   help="failures to search a corrective action for (random subset; 0 = none, reflector only; "
                        "default 400)")
    p.add_argument("--max-failures", type=int, default=0, help="label at most this many failures (0 = all)")
    p.add_argument("--disturb", choices=("auto", *LEVEL_NAMES), default="auto",
                   help="disturbance level of the corrective rollouts (auto: from each bag's metadata, default)")
    p.add_argument("--criterion", choices=("any", "discrepancy", "progress"), default="any",
                   help="what resolves a failure: delta within tau_delta, a stage completed, or either (default)")
    p.add_argument("--attempts", type=int, default=2, help="sampling rounds per failure (default 2)")
    p.add_argument("--max-rollouts", type=int, default=12, help="candidates rolled out per round (default 12)")
    p.add_argument("--rollout-steps", type=int, default=8, help="open-loop steps of a correction (default 8)")
    p.add_argument("--continue-steps", type=int, default=12,
                   help="closed-loop steps after it by the feasibility-only controller (default 12: 20 in all, "
                        "eval's recovery window; 0 = open loop only)")
    p.add_argument("--epochs", type=int, default=60, help="training epochs (default 60)")
    p.add_argument("--seed", type=int, default=0, help="seed of the split, the search and the training (default 0)")
    p.add_argument("--holdout", type=float, default=0.2, help="fraction of episodes held out (default 0.2)")
    p.add_argument("--lambda-text", type=float, default=1.0, help="weight of L_text (default 1)")
    p.add_argument("--lambda-act", type=float, default=1.0, help="weight of L_act (default 1; 0 = reflector only)")
    p.add_argument("--lambda-keep", type=float, default=1.0,
                   help="weight of L_keep, the unguided-behaviour anchor (default 1)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--no-progress", action="store_true", help="disable progress output")
    p.add_argument("--json", action="store_true", help="print the final metrics as JSON")
    p.set_defaults(func=run_phase2)

    e = sub.add_parser(
        "phase2-eval", help="recovery after detected failures: full (learned reflector) vs no_reflection",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    e.add_argument("--models", type=Path, default=Path("models"), help="folder with full/ (default models)")
    e.add_argument("--reflector", type=Path, default=Path("models/reflector"),
                   help="`train phase2` output folder (default models/reflector)")
    e.add_argument("--tasks", default="all", help="comma list of tasks or 'all' (default)")
    e.add_argument("--episodes", type=int, default=10, help="episodes per task and base seed (default 10)")
    e.add_argument("--seeds", default="1000", help="base seed(s), comma list (default 1000)")
    e.add_argument("--disturb", choices=LEVEL_NAMES, default="strong", help="default strong")
    e.add_argument("--out", type=Path, default=Path("results/phase2"), help="output folder (resumable)")
    e.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    e.add_argument("--max-steps", type=int, default=0, help="step cap per episode (0 = the task's own)")
    e.add_argument("--recovery-window", type=int, default=20,
                   help="steps after a discrepancy within which a stage completion counts as recovery (default 20)")
    e.add_argument("--bootstrap", type=int, default=10_000, help="bootstrap resamples (default 10000)")
    e.add_argument("--no-progress", action="store_true", help="disable the progress bar")
    e.add_argument("--json", action="store_true", help="print the comparison as JSON")
    e.set_defaults(func=run_phase2_eval)


# ---------------------------------------------------------------------------------------------------
# train phase2


def bag_disturbances(bag: str) -> str | None:
    """The disturbance level a bag was collected under (metadata custom_data), None when it does not say."""
    from physreflect_ros.bag.reader import read_metadata

    p = Path(bag)
    try:
        meta = read_metadata(p if p.is_dir() else p.parent)
    except Exception:  # an unreadable metadata.yaml only means the level must come from --disturb
        return None
    custom = (meta or {}).get("custom_data") or {}
    try:
        level = json.loads(custom.get(DISTURB_KEY, "{}")).get("disturbances")
    except (json.JSONDecodeError, AttributeError):
        return None
    return str(level) if level in LEVEL_NAMES else None


def failure_cases(d_fail: dict[str, Any], rows: np.ndarray, disturb: str, say: Any) -> list[Any]:
    """core.corrective.FailureCase for the given D_fail rows, with each bag's disturbance level."""
    from physreflect_ros.core.corrective import FailureCase

    levels: dict[str, str] = {}
    unknown: set[str] = set()
    cases = []
    for i in rows:
        bag = str(d_fail["bag"][i])
        if bag not in levels:
            found = bag_disturbances(bag)
            if disturb != "auto":
                levels[bag] = disturb
            elif found is not None:
                levels[bag] = found
            else:
                levels[bag] = "none"
                unknown.add(bag)
        cases.append(FailureCase(
            index=int(i), s_t=d_fail["s_t"][i], a_fail=d_fail["a_fail"][i], delta=d_fail["delta"][i],
            instruction=str(d_fail["instruction"][i]), task=str(d_fail["task"][i]), sim_state=d_fail["sim_state"][i],
            disturbances=levels[bag], group=f"{bag}#{int(d_fail['episode_id'][i])}", s_next=d_fail["s_next"][i]))
    if unknown:
        say(f"warning: {len(unknown)} bag(s) do not record their disturbance level; corrective rollouts run "
            f"without disturbances there (pass --disturb): {sorted(unknown)[:3]}")
    return cases


def _phase2_config(args: argparse.Namespace) -> Any:
    from physreflect_ros.core.phase2 import Phase2Config

    return Phase2Config(seed=args.seed, epochs=args.epochs, holdout_fraction=args.holdout,
                        lambda_text=args.lambda_text, lambda_act=args.lambda_act, lambda_keep=args.lambda_keep)


def run_phase2(args: argparse.Namespace) -> int:
    """Label, correct, train; print the reflector's held-out accuracy and the D_ref resolve rate."""
    import time

    import torch
    from tqdm import tqdm

    from physreflect_ros.core.corrective import CorrectionConfig, DRef, build_d_ref
    from physreflect_ros.core.errors import CoreError
    from physreflect_ros.core.guidance import TOKENS
    from physreflect_ros.core.phase2 import label_failures, load_d_fail
    from physreflect_ros.core.phase2_training import train_phase2
    from physreflect_ros.core.teachers import LLMConfig, LLMTeacher, PhysicsTeacher, TeacherError
    from physreflect_ros.graph.factory import load_bundle

    say = (lambda m: print(m, file=sys.stderr, flush=True)) if args.json else (lambda m: print(m, flush=True))
    bad = [f"--{n.replace('_', '-')} {getattr(args, n)}" for n, ok in (
        ("corrections", args.corrections >= 0), ("max_failures", args.max_failures >= 0),
        ("attempts", args.attempts >= 1), ("max_rollouts", args.max_rollouts >= 1),
        ("rollout_steps", 1 <= args.rollout_steps <= 64), ("continue_steps", 0 <= args.continue_steps <= 500),
        ("epochs", args.epochs >= 1),
        ("holdout", 0.0 < args.holdout < 0.9), ("threads", args.threads >= 1)) if not ok]
    if bad:
        print(f"error: out of range: {', '.join(bad)}", file=sys.stderr)
        return 2
    try:
        cfg = _phase2_config(args)
    except CoreError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    try:
        bundle = load_bundle(args.models, "full")
        spec = bundle.state_spec
        d_fail = load_d_fail(args.d_fail)
        digests = {str(x) for x in d_fail["layout_digest"] if str(x)}
        if d_fail["s_t"].shape[1] != spec.dim or (digests and digests != {spec.digest}):
            print(f"error: refusing {args.d_fail}: its states have layout {sorted(digests) or '?'} "
                  f"({d_fail['s_t'].shape[1]} dims), the models {spec.digest} ({spec.dim} dims)", file=sys.stderr)
            return 1
        n_all = len(d_fail["s_t"])
        if args.max_failures and n_all > args.max_failures:
            keep = np.sort(np.random.default_rng(args.seed).choice(n_all, args.max_failures, replace=False))
            d_fail = _subset(d_fail, keep)
        physics = PhysicsTeacher(spec)
        try:
            teacher = physics if args.teacher == "physics" else LLMTeacher(LLMConfig(), spec)
        except TeacherError as exc:
            print(f"error: --teacher llm: {exc}", file=sys.stderr)
            return 2
        labelled = label_failures(d_fail, teacher, spec)
        if labelled.rows is None:  # label_failures always sets them; narrows the type
            msg = "label_failures returned no row indices"
            raise CoreError(msg)
        unlabelled = len(d_fail["s_t"]) - len(labelled.labels)
        reference = labelled.labels if teacher is physics else [
            physics.label(_context(d_fail, int(i))).token for i in labelled.rows]
        say(f"D_fail: {n_all} failures in {args.d_fail}; {len(labelled.labels)} labelled by the {args.teacher} "
            f"teacher ({unlabelled} left out)")
        tau = bundle.tau_delta
        if tau is None:
            print("error: the checkpoint has no tau_delta", file=sys.stderr)
            return 1
        label_of = dict(zip(labelled.rows.tolist(), labelled.labels, strict=True))
        d_ref_report: dict[str, Any] = {}
        if args.d_ref is not None:
            d_ref = DRef.load_npz(args.d_ref, spec)
            say(f"D_ref: {len(d_ref)} corrections from {args.d_ref}")
        else:
            has_state = [int(i) for i in labelled.rows if d_fail["sim_state"][int(i)].size > 0]
            rng = np.random.default_rng(args.seed)
            pick = np.sort(rng.choice(has_state, size=min(args.corrections, len(has_state)), replace=False)) \
                if has_state and args.corrections else np.zeros(0, dtype=np.int64)
            cases = failure_cases(d_fail, pick, args.disturb, say)
            from physreflect_ros.sim.restore import SimRestorer

            ccfg = CorrectionConfig(attempts=args.attempts, max_rollouts=args.max_rollouts,
                                    rollout_steps=args.rollout_steps, continue_steps=args.continue_steps,
                                    criterion=args.criterion, seed=args.seed)
            from physreflect_ros.core.controller import ExecutionConfig
            from physreflect_ros.core.corrective import ControllerContinuation
            from physreflect_ros.graph.factory import controller_from_bundle

            cont = ControllerContinuation(controller_from_bundle(bundle, ExecutionConfig(variant="no_reflection")))
            bar = tqdm(total=len(cases), desc="D_ref", disable=args.no_progress, dynamic_ncols=True, file=sys.stderr)
            n_ok = [0]

            def tick(c: Any) -> None:
                n_ok[0] += int(c.resolved)
                bar.update(1)
                bar.set_postfix(resolved=n_ok[0], refresh=False)

            d_ref, rep, _ = build_d_ref(cases, [label_of[c.index] for c in cases], policy=bundle.build_policy(),
                                        scorer=bundle.build_scorer(), tau=tau, spec=spec, sim=SimRestorer(),
                                        config=ccfg, on_case=tick, continuation=cont)
            bar.close()
            args.out.mkdir(parents=True, exist_ok=True)
            d_ref.save_npz(args.out / "d_ref.npz")
            d_ref_report = rep.to_dict()
            (args.out / "d_ref_report.json").write_text(json.dumps(d_ref_report, indent=2) + "\n")
            say(f"D_ref: {rep.resolved} of {rep.attempted - rep.no_sim_state} failures got a resolving correction "
                f"({_pct(rep.resolve_rate)}; criterion {args.criterion}; {rep.rollouts} rollouts, "
                f"{rep.wall_s:.0f} s; restore check: max |delta replayed - recorded| {rep.replay_error_max:.2g})")
        scale = tau.scale if tau.scale is not None else bundle.norm_stats.delta_std.tolist()
        extra = {"teacher": args.teacher, "d_fail": {"path": str(args.d_fail), "failures": n_all,
                                                     "labelled": len(labelled.labels), "unlabelled": unlabelled},
                 "d_ref": d_ref_report or {"from": str(args.d_ref), "size": len(d_ref)}, "models": str(args.models)}
        outcome = train_phase2(labelled, d_ref, bundle.build_policy(), spec=spec, stats=bundle.norm_stats,
                               delta_scale=scale, config=cfg, out=args.out, reference_labels=reference,
                               extra_metrics=extra, progress=not args.no_progress, log=say)
    except (CoreError, OSError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    m = outcome.metrics
    if args.json:
        print(json.dumps(m, default=float))
        return 0
    _print_reflector(m, list(TOKENS), args.teacher)
    pol = m["policy"]
    if "heldout_nll_guided_before" in pol and pol["d_ref_train"]:
        state = (f"fine-tuned, epoch {pol['selected_epoch']} kept" if pol["fine_tuned"]
                 else "left as it was: no epoch improved the held-out policy loss")
        print(f"guided policy ({state}): held-out NLL per action dim of a_succ given l (+) g "
              f"{pol['heldout_nll_guided_before']:.3f} -> {pol['heldout_nll_guided_after']:.3f}, given l alone "
              f"{pol['heldout_nll_plain_before']:.3f} -> {pol['heldout_nll_plain_after']:.3f}; unguided anchor "
              f"{pol['heldout_keep_nll_before']:.3f} -> {pol['heldout_keep_nll_after']:.3f}  "
              f"[D_ref {pol['d_ref_train']} train / {pol['d_ref_heldout']} held out, {pol['policy_steps']} steps]")
    else:
        print("guided policy: not fine-tuned (no resolved corrections in the training split)")
    print(f"wrote {outcome.reflector_path}" + (f", {outcome.policy_path}" if outcome.policy_path else "")
          + f", {args.out / 'metrics.json'}, {args.out / 'loss_curves.png'}  ({time.perf_counter() - t0:.0f} s)")
    return 0


def _subset(d_fail: dict[str, Any], rows: np.ndarray) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d_fail.items():
        if k == "diagnostic_names":
            out[k] = v
        elif k == "sim_state":
            out[k] = [v[i] for i in rows]
        else:
            out[k] = v[rows]
    return out


def _context(d_fail: dict[str, Any], i: int) -> Any:
    from physreflect_ros.core.teachers import FailureContext

    names = list(d_fail["diagnostic_names"])
    diag = {n: float(v) for n, v in zip(names, d_fail["diagnostics"][i], strict=True) if not math.isnan(float(v))}
    return FailureContext(d_fail["s_t"][i], d_fail["a_fail"][i][None], d_fail["delta"][i],
                          str(d_fail["instruction"][i]), diag)


def _pct(x: float) -> str:
    return "n/a" if x is None or math.isnan(x) else f"{100 * x:.1f}%"


def _print_reflector(m: dict[str, Any], tokens: list[str], teacher: str) -> None:
    h, hp = m["reflector_heldout"], m["reflector_heldout_vs_physics"]
    verdict = "meets" if hp["accuracy"] >= 0.8 else "below"
    print(f"reflector: held-out accuracy vs the physics teacher {_pct(hp['accuracy'])} ({verdict} the 80% target; "
          f"balanced {_pct(hp['balanced_accuracy'])}, majority baseline {_pct(hp['majority_baseline'])}) on "
          f"{hp['n']} failures of {m['heldout_episodes']} held-out episodes; "
          f"train {_pct(m['reflector_train']['accuracy'])}"
          + (f"; vs the {teacher} teacher {_pct(h['accuracy'])}" if teacher != "physics" else ""))
    print(f"  confidence: mean {hp['mean_confidence']:.2f}, when right {hp['confidence_correct']:.2f}, when wrong "
          f"{hp['confidence_wrong']:.2f}, ECE {hp['ece']:.3f}")
    conf = np.asarray(hp["confusion"])
    used = [k for k in range(len(tokens)) if conf[k].sum() or conf[:, k].sum()]
    short = [tokens[k][:10] for k in used]
    print("  held-out confusion (rows: physics teacher, columns: reflector)")
    print("  " + " " * 17 + "".join(f"{s:>11s}" for s in short) + "     recall")
    for k in used:
        row = conf[k]
        rec = row[k] / row.sum() if row.sum() else float("nan")
        print(f"  {tokens[k]:17s}" + "".join(f"{int(row[j]):11d}" for j in used) + f"  {_pct(rec):>9s}")


# ---------------------------------------------------------------------------------------------------
# train phase2-eval


def recovery_summary(records: list[dict[str, Any]], variant: str, window: int) -> dict[str, Any]:
    """Recovery after detected discrepancies for one variant's records (eval.report.episode_recovery)."""
    from physreflect_ros.eval.report import episode_recovery
    from physreflect_ros.eval.stats import proportion

    rs = [r for r in records if r["variant"] == variant]
    per = [episode_recovery(r.get("per_step") or {}, window) for r in rs]
    with_disc = [r for r in rs if r["discrepancies"] > 0]
    events = sum(p["events"] for p in per)
    recovered = sum(p["recovered"] for p in per)
    return {
        "episodes": len(rs), "episodes_with_discrepancy": len(with_disc),
        "discrepancy_events": events, "recovered_events": recovered,
        "recovery_rate": recovered / events if events else math.nan,
        "episodes_recovered": sum(1 for p in per if p["recovered"] > 0),
        "success_after_discrepancy": proportion(sum(bool(r["success"]) for r in with_disc), len(with_disc)),
        "success": proportion(sum(bool(r["success"]) for r in rs), len(rs)),
        "stages_done_mean": float(np.mean([sum(map(bool, r["stages_done"])) for r in rs])) if rs else math.nan,
        "reflections": int(sum(r["reflections"] for r in rs)),
    }


def run_phase2_eval(args: argparse.Namespace) -> int:
    """Paired full (learned reflector) vs no_reflection episodes and their recovery rates."""
    from physreflect_ros.eval import runner
    from physreflect_ros.eval.errors import EvalConfigError, EvalError, exit_code
    from physreflect_ros.eval.records import TASKS, jsonable
    from physreflect_ros.eval.report import write_all
    from physreflect_ros.eval.stats import BOOTSTRAP_SEED

    say = (lambda m: print(m, file=sys.stderr, flush=True)) if args.json else (lambda m: print(m, flush=True))
    variants = ("no_reflection", "full")
    try:
        if not (args.reflector / "reflector.pt").is_file() and not args.reflector.is_file():
            msg = f"--reflector {args.reflector}: no reflector.pt there (run `physreflect train phase2` first)"
            raise EvalConfigError(msg)
        if args.recovery_window < 1 or args.bootstrap < 100:
            msg = f"--recovery-window must be >= 1 and --bootstrap >= 100, got {args.recovery_window}, {args.bootstrap}"
            raise EvalConfigError(msg)
        tasks = runner.parse_names(args.tasks, TASKS, "task")
        seeds = runner.parse_seeds(args.seeds)
        argv = ["--tasks", ",".join(tasks), "--variants", ",".join(variants), "--episodes", str(args.episodes),
                "--seeds", ",".join(map(str, seeds)), "--disturb", args.disturb, "--workers", str(args.workers),
                "--in-process", "--models", str(args.models), "--max-steps", str(args.max_steps), "--out",
                str(args.out), "--no-expert", "--reflector", str(args.reflector)]
        cfg = runner.EvalConfig(tasks=tasks, variants=variants, seeds=seeds, episodes=args.episodes, out=args.out,
                                models=args.models, disturb=args.disturb, max_steps=args.max_steps,
                                workers=args.workers, expert=False, argv=argv, reflector=args.reflector)
        say(f"[phase2-eval] {len(cfg.jobs())} episodes: {len(tasks)} tasks x {variants} x {len(seeds)} seed(s) x "
            f"{args.episodes}, disturbances {args.disturb}, reflector {args.reflector}")
        outcome = runner.run_eval(cfg, progress=not args.no_progress, log=say)
        hashes = runner.checkpoint_hashes(cfg.models, cfg.checkpoint_kinds(), cfg.reflector)
    except EvalError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exit_code(exc)
    records = outcome.records
    if not records:
        return 130 if outcome.interrupted else 1
    meta = runner.run_meta(cfg, argv, hashes)
    doc = write_all(cfg.out, records, meta, n_boot=args.bootstrap, boot_seed=BOOTSTRAP_SEED,
                    recovery_window=args.recovery_window, plots=False)
    q2 = next((q for q in doc["results"]["questions"]["q2_reflection"]
               if q["treated"] == "full" and q["reference"] == "no_reflection"), None)
    summary = {
        "disturb": args.disturb, "recovery_window_steps": args.recovery_window, "reflector": str(args.reflector),
        "variants": {v: recovery_summary(records, v, args.recovery_window) for v in variants},
        "paired_full_minus_no_reflection": None if q2 is None or q2.get("missing") else {
            k: {f: q2["metrics"][k][f] for f in ("diff", "lo", "hi", "verdict")} for k in q2["metrics"]},
        "report": str(cfg.out / "report.md"),
    }
    (cfg.out / "phase2_eval.json").write_text(json.dumps(jsonable(summary), indent=2) + "\n")
    if args.json:
        print(json.dumps(jsonable(summary)))
        return 130 if outcome.interrupted else 0
    names = {"full": "reflection-guided resampling (full, learned reflector)",
             "no_reflection": "simple resampling (no_reflection)"}
    for v in variants:
        s = summary["variants"][v]
        sad = s["success_after_discrepancy"]
        print(f"{names[v]}: recovery {_pct(s['recovery_rate'])} ({s['recovered_events']}/{s['discrepancy_events']} "
              f"discrepancies followed by a stage completion within {args.recovery_window} steps) over "
              f"{s['episodes']} episodes ({s['episodes_with_discrepancy']} with a discrepancy, "
              f"{s['episodes_recovered']} recovered at least once); success after a discrepancy "
              f"{sad['successes']}/{sad['n']}; "
              f"mean stages done {s['stages_done_mean']:.2f}")
    pd = summary["paired_full_minus_no_reflection"]
    if pd:
        r = pd["recovery_rate"]
        print(f"paired difference in recovery (full - no_reflection): {_signed(r['diff'])} "
              f"[{_signed(r['lo'])}, {_signed(r['hi'])}] ({r['verdict']})")
    print(f"report: {cfg.out / 'report.md'}, {cfg.out / 'phase2_eval.json'}")
    return 130 if outcome.interrupted else 0


def _signed(x: float | None) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:+.1f} pts"
