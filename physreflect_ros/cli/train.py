"""`physreflect train ...`: Phase I training, Phase II (cli/train_phase2.py), toy datasets and the E_feas benchmark.

Heavy imports (torch, the core package) happen inside each command so `physreflect --help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from physreflect_ros.cli import module_doc


def _positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {v}")
    return v


def register(subparsers: Any) -> None:
    """Add the `train` parser and its nested subcommands."""
    p = subparsers.add_parser(
        "train",
        help="train the feasibility backbone and policy (Algorithm 1, Phase I) and the reflector (Phase II)",
        description="Training, dataset and benchmark tools of the PhysReflect core.",
    )
    sub = p.add_subparsers(dest="train_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    ph = sub.add_parser(
        "phase1",
        help="run joint pretraining, evaluator refinement and policy alignment",
        description=(
            "Phase I of Algorithm 1 on bags (folders, .mcap files, folders of bags) and/or .npz datasets; "
            "resumable in --out. With D_hq from bags, the held-out D_hq episodes and infeasible segments "
            "built from their saved sim states are written to OUT/eval_set.npz and evaluated."
        ),
    )
    ph.add_argument("--mix", required=True, nargs="+", type=Path, help="D_mix: bags and/or .npz files")
    ph.add_argument("--hq", nargs="+", type=Path, default=None, help="D_hq: bags and/or .npz (default: D_mix)")
    ph.add_argument("--dart", nargs="+", type=Path, default=None,
                    help="DART bags (collect --kind dart): extra policy data, the expert's labels on noisy executions")
    ph.add_argument("--guided", nargs="+", type=Path, default=None, metavar="D_REF.npz",
                    help="corrections the policy learns under their guidance token (`train recovery`'s d_ref.npz): "
                         "guided_share of each policy batch")
    ph.add_argument("--config", type=Path, default=None, help="YAML with Phase1Config keys (optionally under 'phase1')")
    ph.add_argument(
        "--out", required=True, type=Path, help="output directory (checkpoint.pt, metrics.json, loss_curves.png)"
    )
    ph.add_argument("--state-spec", type=Path, default=None, help="StateSpec JSON if the dataset does not carry one")
    ph.add_argument("--ct", action="store_true", help="train the -CT ablation (lambda_cyc = 0)")
    ph.add_argument("--seed", type=int, default=None, help="override the config's seed")
    ph.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override one Phase1Config key (VALUE read as YAML), e.g. --set policy_ema=0;"
                         " repeatable, applied after --config and before --ct/--seed")
    ph.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    ph.add_argument("--no-eval-set", action="store_true", help="do not build OUT/eval_set.npz")
    ph.add_argument("--no-progress", action="store_true", help="disable progress bars")
    ph.set_defaults(func=_phase1)

    ev = sub.add_parser(
        "eval",
        help="evaluate a checkpoint on held-out D_hq: forward/inverse/cycle errors and E_feas AUROC",
        description=(
            "Forward MSE, inverse MSE, cycle error (normalized units) on the held-out D_hq transitions of "
            "MODEL/eval_set.npz, and how E_feas separates executed expert segments (positives) from "
            "segments the simulator labelled infeasible (AUROC; false-accept / false-reject rate, precision "
            "and balanced accuracy at the checkpoint's tau_E)."
        ),
    )
    ev.add_argument("--model", required=True, type=Path, help="model dir (checkpoint.pt, eval_set.npz) or a .pt")
    ev.add_argument("--eval-set", type=Path, default=None, help="eval set .npz (default MODEL/eval_set.npz)")
    ev.add_argument("--candidates", type=Path, default=None,
                    help="also score a policy candidate set (`train candidate-set`): AUROC and tau_E's accept rates")
    ev.add_argument("--compare", type=Path, default=None,
                    help="second model dir (e.g. models/ct): paired bootstrap CIs of the differences in AUROC, "
                         "false-accept and feasible-accept rate on the same segments")
    ev.add_argument("--bootstrap", type=_positive_int, default=2000,
                    help="bootstrap resamples for --compare (default 2000)")
    ev.add_argument("--json", action="store_true", help="print one flat JSON object")
    ev.set_defaults(func=_eval)

    cs = sub.add_parser(
        "candidate-set",
        help="sample policy candidates at held-out expert states and label them by simulating each",
        description=(
            "The segments feasibility selection actually ranks: K candidates of MODEL's built-in policy at "
            "every STRIDE-th held-out D_hq segment start (the training split), each executed from the saved "
            "simulator state and labelled infeasible by the eval set's outcome thresholds. Read by "
            "`train eval --candidates`."
        ),
    )
    cs.add_argument("--model", required=True, type=Path, help="model dir whose policy samples (and whose split)")
    cs.add_argument("--hq", required=True, nargs="+", type=Path, help="the D_hq bags the model was trained on")
    cs.add_argument("--out", required=True, type=Path, help="output .npz")
    cs.add_argument("--k", type=int, default=8, help="candidates per state (default 8)")
    cs.add_argument("--stride", type=int, default=8, help="every STRIDE-th held-out segment start (default 8)")
    cs.add_argument("--temperature", type=float, default=1.0, help="sampling temperature (default 1.0)")
    cs.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    cs.add_argument("--no-progress", action="store_true", help="disable progress output")
    cs.set_defaults(func=_candidate_set)

    ro = sub.add_parser(
        "rollout",
        help="success rate of a variant on fresh seeds (in-process runner)",
        description=(
            "Episodes through graph.episode.run_episode with graph.factory.load_controller. Episode e of task T "
            "uses sim seed collect.episode_seed(SEED, T, e, 'eval'), disjoint from the collect seeds."
        ),
    )
    ro.add_argument("--model-dir", type=Path, default=Path("models"), help="models dir holding full/ and ct/")
    ro.add_argument("--variant", default="base", help="base, no_reflection, no_feasibility, no_cycle_training, full")
    ro.add_argument("--task", default="all", help="task name or 'all'")
    ro.add_argument("--episodes", type=int, default=20, help="episodes per task (default 20)")
    ro.add_argument("--seed", type=int, default=1000, help="base seed (default 1000)")
    ro.add_argument("--k", type=int, default=None, help="candidates per attempt (default ExecutionConfig)")
    ro.add_argument("--temperature", type=float, default=None, help="sampling temperature (default ExecutionConfig)")
    ro.add_argument("--execute-steps", type=int, default=None,
                    help="actions executed per decision (default ExecutionConfig)")
    ro.add_argument("--disturbances", default="none", help="none (default), mild, strong")
    ro.add_argument("--json", action="store_true", help="print one JSON object")
    ro.add_argument("--no-progress", action="store_true", help="disable the progress bar")
    ro.set_defaults(func=_rollout)

    cal = sub.add_parser(
        "calibrate",
        help="recalibrate tau_delta from successful transitions recorded under deployment conditions",
        description=(
            "tau_delta from training is calibrated on noise-free simulated steps. This recomputes it (same "
            "quantile and per-dim scale unless --quantile) from the successful episodes of recorded bags, "
            "e.g. expert or teleop runs with the deployment's sensor noise, and writes a copy of the model "
            "dir with the new tolerance. tau_E and the weights are unchanged."
        ),
    )
    cal.add_argument("--model", required=True, type=Path, help="model dir (checkpoint.pt) to start from")
    cal.add_argument("--data", required=True, nargs="+", type=Path, help="bags recorded under deployment conditions")
    cal.add_argument("--out", required=True, type=Path, help="output model dir (may equal --model)")
    cal.add_argument("--quantile", type=float, default=None, help="nominal quantile (default: the checkpoint's)")
    cal.add_argument("--all-episodes", action="store_true",
                     help="use every episode, not only those that ended in success")
    cal.set_defaults(func=_calibrate)

    cp = sub.add_parser(
        "calibrate-policy",
        help="fit tau_delta and tau_E to the policy they judge, from its own closed-loop episodes",
        description=module_doc("physreflect_ros.eval.policy_calibration"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    cp.add_argument("--models", type=Path, default=Path("models"), help="folder with full/ and ct/ (default models)")
    cp.add_argument("--tasks", default="all", help="comma list of tasks, or 'all' (default)")
    cp.add_argument("--seeds", default="557", help="base seed(s) of the scenes, comma list (default 557, a development "
                    "seed; never the report's)")
    cp.add_argument("--episodes", type=_positive_int, default=20, help="episodes per task (default 20; half held out)")
    cp.add_argument("--quantile", type=float, default=0.95, help="nominal quantile of tau_delta (default 0.95)")
    cp.add_argument("--tau-e-quantile", type=float, default=0.95,
                    help="quantile of the successful episodes' candidate energies that tau_E is set to (default 0.95)")
    cp.add_argument("--out", required=True, type=Path,
                    help="output folder (full/ and ct/ written there; may equal --models)")
    cp.add_argument("--save-steps", type=Path, default=None, metavar="NPZ",
                    help="also write every step (s_t, a_t, s_t+1, the K candidates, episode, success) to NPZ")
    cp.add_argument("--json", action="store_true", help="print the reports as JSON")
    cp.set_defaults(func=_calibrate_policy)

    rf = sub.add_parser(
        "refit",
        help="fine-tune F and G (not the policy) on the policy's own transitions (calibrate-policy --save-steps)",
        description=module_doc("physreflect_ros.core.refit"), formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    rf.add_argument("--models", type=Path, default=Path("models"), help="folder with full/ and ct/ (default models)")
    rf.add_argument("--data", required=True, nargs="+", type=Path, help="policy_steps NPZ files")
    rf.add_argument("--epochs", type=_positive_int, default=6, help="epochs (default 6)")
    rf.add_argument("--lr", type=float, default=3e-4, help="learning rate (default 3e-4)")
    rf.add_argument("--out", required=True, type=Path, help="output folder (full/ and ct/)")
    rf.set_defaults(func=_refit)

    toy = sub.add_parser(
        "toy-data",
        help="write toy point-mass D_mix / D_hq datasets for smoke tests",
        description="Toy world with actuator saturation and a table contact (core.toy).",
    )
    toy.add_argument("--out", required=True, type=Path, help="directory for mix.npz and hq.npz")
    toy.add_argument("--episodes", type=int, default=400, help="episodes in D_mix (D_hq gets half)")
    toy.add_argument("--random-fraction", type=float, default=0.4, help="fraction of random-action episodes in D_mix")
    toy.add_argument("--seed", type=int, default=0)
    toy.set_defaults(func=_toy)

    from physreflect_ros.core import bench

    b = sub.add_parser(
        "bench-energy", help="benchmark E_feas scoring latency (K candidates x H steps)", description=bench.__doc__
    )
    bench.add_arguments(b)
    b.set_defaults(func=bench.run_from_args)

    from physreflect_ros.cli import train_phase2, train_recovery

    train_phase2.add_parsers(sub)
    train_recovery.add_parsers(sub)


def _phase1(args: argparse.Namespace) -> int:
    import time

    import torch

    from physreflect_ros.bag.dataset import LoadReport, load_dataset
    from physreflect_ros.core.errors import CoreError
    from physreflect_ros.core.state_spec import StateSpec, StateSpecError
    from physreflect_ros.core.training import Phase1Config, train_phase1

    torch.set_num_threads(max(1, args.threads))
    t0 = time.perf_counter()
    try:
        cfg = Phase1Config.from_yaml(args.config) if args.config else Phase1Config()
        over: dict[str, Any] = parse_overrides(args.overrides)
        if args.ct:
            over["lambda_cyc"] = 0.0
        if args.seed is not None:
            over["seed"] = args.seed
        if over:
            cfg = Phase1Config.from_dict({**cfg.to_dict(), **over})
        spec = None
        if args.state_spec is not None:
            spec = StateSpec.from_dict(json.loads(args.state_spec.read_text()))
        elif any(not str(p).endswith(".npz") for p in [*args.mix, *(args.hq or [])]):
            from physreflect_ros.sim.perception import STATE_SPEC

            spec = STATE_SPEC
        rep_mix, rep_hq = LoadReport(), LoadReport()
        mix, spec = load_dataset(args.mix, spec, report=rep_mix)
        for line in rep_mix.lines():
            print(f"D_mix {line}")
        hq = None
        if args.hq is not None:
            # D_hq: only episodes that ended in success
            hq, spec = load_dataset(args.hq, spec, successful_only=True, report=rep_hq)
            for line in rep_hq.lines():
                print(f"D_hq  {line}")
        if spec is None:
            print("error: the dataset carries no StateSpec; pass --state-spec", file=sys.stderr)
            return 2
        dart = None
        if args.dart is not None:
            rep_dart = LoadReport()
            dart, spec = load_dataset(args.dart, spec, successful_only=True, report=rep_dart)
            for line in rep_dart.lines():
                print(f"D_dart {line}")
        guided = _guided(args.guided, spec)
        print(f"D_mix: {len(mix)} transitions, {len(np.unique(mix.episode_ids))} episodes; "
              f"D_hq: {len(hq) if hq is not None else 'D_mix'}; D_dart: {len(dart) if dart is not None else 0}; "
              f"guided: {len(guided) if guided is not None else 0}")
        res = train_phase1(cfg, mix, hq, spec, args.out, progress=not args.no_progress, log=print, d_dart=dart,
                           d_guided=guided)
        train_s = time.perf_counter() - t0
        hq_bags = [p for p in (args.hq or []) if not str(p).endswith(".npz")]
        if hq_bags and len(hq_bags) == len(args.hq) and not args.no_eval_set:
            from physreflect_ros.core import evaluation as evalset
            from physreflect_ros.eval.labelled_sets import build_eval_set

            es = build_eval_set(hq_bags, spec, cfg, progress=not args.no_progress)
            es.save(args.out / "eval_set.npz")
            print(f"eval set: {es.summary()}")
            ev = evalset.evaluate_checkpoint(args.out / "checkpoint.pt", es)
            evalset.add_to_metrics(args.out / "metrics.json", ev, train_s, time.perf_counter() - t0)
            print("eval: " + ", ".join(f"{k}={v:.4g}" for k, v in ev.items() if isinstance(v, float)))
    except (CoreError, StateSpecError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    final = res.metrics["final"]
    print(
        f"checkpoint: {res.checkpoint_path}  variant={final['variant']}  tau_E={res.tau_e:.4g}  "
        f"forward_mse={final['forward_mse']:.4g}  inverse_mse={final['inverse_mse']:.4g}  "
        f"cycle_error={final['cycle_error']:.4g}  wall={time.perf_counter() - t0:.0f}s"
    )
    return 0


def _guided(paths: list[Path] | None, spec: Any) -> Any:
    """The D_ref files of --guided as one DRef (None without any); DatasetError naming a file that does not fit."""
    if not paths:
        return None
    from physreflect_ros.core.corrective import DRef

    parts = [DRef.load_npz(p, spec) for p in paths]
    if len(parts) == 1:
        return parts[0]
    # episode groups are named per file, so that two collections' episodes stay apart
    return DRef(
        np.concatenate([d.s_t for d in parts]), np.concatenate([d.a_fail for d in parts]),
        np.concatenate([d.delta for d in parts]), [x for d in parts for x in d.instructions],
        [x for d in parts for x in d.tokens], np.concatenate([d.a_succ for d in parts]),
        np.concatenate([np.char.add(f"{i}:", d.groups.astype(str)) for i, d in enumerate(parts)]),
        np.concatenate([d.rows for d in parts]), parts[0].layout_digest,
    )


def _eval(args: argparse.Namespace) -> int:
    from physreflect_ros.core import evaluation as evalset
    from physreflect_ros.core.errors import CoreError

    model = args.model
    ckpt = model if model.is_file() else model / "checkpoint.pt"
    es_path = args.eval_set or (ckpt.parent / "eval_set.npz")
    try:
        import torch

        torch.set_num_threads(1)
        es = evalset.EvalSet.load(es_path)
        ev = evalset.evaluate_checkpoint(ckpt, es)
        comparisons = _eval_extras(args, ckpt, es, ev)
    except (CoreError, OSError, KeyError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(ev))
        return 0
    print(f"{ckpt} ({ev['variant']}) on {es_path}:")
    print(f"  held-out D_hq transitions {ev['n_transitions']}: forward_mse {ev['forward_mse']:.4g}  "
          f"inverse_mse {ev['inverse_mse']:.4g}  cycle_error {ev['cycle_error']:.4g}  (normalized units)")
    print(f"  E_feas: {ev['n_feasible']} executed expert segments vs {ev['n_infeasible']} simulator-labelled "
          f"infeasible segments: AUROC {ev['auroc']:.4f}")
    print(f"  at tau_E={ev['tau_e']:.4g}: false-accept {ev['false_accept_rate']:.3f}  false-reject "
          f"{ev['false_reject_rate']:.3f}  precision {ev['precision_at_tau_e']:.3f}  balanced accuracy "
          f"{ev['balanced_accuracy_at_tau_e']:.3f}")
    per = {k[len("auroc_reason_"):]: v for k, v in ev.items() if k.startswith("auroc_reason_")}
    print("  AUROC by outcome reason: " + ", ".join(f"{k} {v:.3f}" for k, v in per.items()))
    if "candidates_auroc" in ev:
        print(f"  policy candidates ({ev['candidates_n_feasible']:.0f} feasible, {ev['candidates_n_infeasible']:.0f} "
              f"infeasible): AUROC {ev['candidates_auroc']:.4f}; at tau_E accepts "
              f"{100 * ev['candidates_feasible_accept']:.1f}% of feasible, "
              f"{100 * ev['candidates_false_accept']:.1f}% of infeasible")
    for label, cmp in comparisons:
        print(f"  {ckpt.parent.name} - {args.compare.name} on {label} ({cmp['n_feasible']:.0f} feasible, "
              f"{cmp['n_infeasible']:.0f} infeasible; paired bootstrap 95% CI):")
        for name in ("auroc", "false_accept", "feasible_accept"):
            print(f"    {name:15s} {cmp[name + '_a']:.4f} vs {cmp[name + '_b']:.4f}: {cmp[name + '_diff']:+.4f} "
                  f"[{cmp[name + '_diff_lo']:+.4f}, {cmp[name + '_diff_hi']:+.4f}]")
    return 0


def _eval_extras(args: argparse.Namespace, ckpt: Path, es: Any, ev: dict[str, Any]) -> list[tuple[str, Any]]:
    """--candidates and --compare: adds flat keys to ev, returns the comparisons to print."""
    if args.candidates is None and args.compare is None:
        return []
    from physreflect_ros.core import evaluation as evalset
    from physreflect_ros.core.checkpoint import load_checkpoint

    a = load_checkpoint(ckpt)
    sets: list[tuple[str, str, tuple[Any, Any], tuple[Any, Any]]] = [
        ("evalset", "the eval set (expert vs infeasible segments)", (es.pos_states, es.pos_segments),
         (es.neg_states, es.neg_segments)),
    ]
    if args.candidates is not None:
        from physreflect_ros.sim.infeasible import CandidateSet

        cs = CandidateSet.load(args.candidates)
        y = cs.infeasible
        if y.all() or not y.any():
            msg = f"{args.candidates}: the candidate set needs both feasible and infeasible candidates"
            raise ValueError(msg)
        ok, bad = (cs.states[~y], cs.segments[~y]), (cs.states[y], cs.segments[y])
        sets.append(("candidates", "policy candidates", ok, bad))
        scorer = a.build_scorer()
        e_ok, e_bad = evalset.segment_energies(scorer, *ok), evalset.segment_energies(scorer, *bad)
        ev.update({"candidates_auroc": evalset.auroc(e_bad, e_ok),
                   "candidates_false_accept": float(np.mean(e_bad <= a.tau_e)),
                   "candidates_feasible_accept": float(np.mean(e_ok <= a.tau_e)),
                   "candidates_n_feasible": float(len(e_ok)), "candidates_n_infeasible": float(len(e_bad))})
    out: list[tuple[str, Any]] = []
    if args.compare is not None:
        other = args.compare if args.compare.is_file() else args.compare / "checkpoint.pt"
        b = load_checkpoint(other, a.state_spec)
        for key, label, ok, bad in sets:
            cmp = evalset.compare_calibration(a, b, ok, bad, n_boot=args.bootstrap)
            ev.update({f"compare_{key}_{k}": v for k, v in cmp.items()})
            out.append((label, cmp))
    return out


def _candidate_set(args: argparse.Namespace) -> int:
    import torch

    from physreflect_ros.core.checkpoint import load_checkpoint
    from physreflect_ros.core.errors import CoreError
    from physreflect_ros.core.training import Phase1Config
    from physreflect_ros.eval.labelled_sets import build_candidate_set

    torch.set_num_threads(1)
    try:
        b = load_checkpoint(args.model if args.model.is_file() else args.model / "checkpoint.pt")
        cfg = Phase1Config.from_dict(b.config)
        cs = build_candidate_set(args.hq, b.state_spec, cfg, b.build_policy(), k=args.k, stride=args.stride,
                                 temperature=args.temperature, seed=args.seed, progress=not args.no_progress)
    except (CoreError, OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cs.save(args.out)
    print(f"{cs.meta['candidates']} candidates at {cs.meta['states']} held-out states, "
          f"{cs.meta['infeasible']} infeasible -> {args.out}")
    return 0


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """KEY=VALUE strings -> {KEY: YAML value}; ConfigError naming the item that has no '='."""
    import yaml

    from physreflect_ros.core.errors import ConfigError

    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            msg = f"--set expects KEY=VALUE, got {item!r}"
            raise ConfigError(msg)
        try:
            out[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            msg = f"--set {key.strip()}: value {value!r} is not valid YAML ({exc})"
            raise ConfigError(msg) from None
    return out


def _rollout(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from physreflect_ros.cli.collect import TASK_IDS, episode_seed
    from physreflect_ros.core.controller import ExecutionConfig
    from physreflect_ros.core.errors import CoreError
    from physreflect_ros.graph.episode import run_episode
    from physreflect_ros.graph.factory import load_controller

    tasks = list(TASK_IDS) if args.task == "all" else [args.task]
    if any(t not in TASK_IDS for t in tasks):
        print(f"error: unknown task {args.task!r}", file=sys.stderr)
        return 2
    kw: dict[str, Any] = {"variant": args.variant}
    if args.k is not None:
        kw["k"] = args.k
    if args.temperature is not None:
        kw["temperature"] = args.temperature
    if args.execute_steps is not None:
        kw["execute_steps"] = args.execute_steps
    try:
        cfg = ExecutionConfig(**kw)
        ctrl = load_controller(args.model_dir, cfg)
    except CoreError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    out: dict[str, Any] = {"variant": args.variant, "seed": args.seed, "episodes": args.episodes,
                           "temperature": cfg.temperature, "k": cfg.k, "execute_steps": cfg.execute_steps,
                           "tasks": {}}
    bar = tqdm(total=len(tasks) * args.episodes, desc=f"rollout {args.variant}", disable=args.no_progress,
               dynamic_ncols=True)
    for task in tasks:
        ok, steps, stages = 0, 0, 0
        for e in range(args.episodes):
            res = run_episode(task, episode_seed(args.seed, task, e, "eval"), source="policy", controller=ctrl,
                              disturbances=args.disturbances, episode_id=e, record_sim_state=False)
            ok += int(res.success)
            steps += res.steps
            stages += sum(bool(x) for x in res.stages_done)
            bar.update(1)
        out["tasks"][task] = {"success": ok, "episodes": args.episodes, "success_rate": ok / args.episodes,
                              "mean_steps": steps / args.episodes, "mean_stages_done": stages / args.episodes}
    bar.close()
    total = sum(v["success"] for v in out["tasks"].values())
    out["success_rate"] = total / (len(tasks) * args.episodes)
    if args.json:
        print(json.dumps(out))
        return 0
    for task, v in out["tasks"].items():
        print(f"{task:14s} {v['success']:3d}/{v['episodes']} ({100 * v['success_rate']:.0f}%)  "
              f"mean steps {v['mean_steps']:.0f}  mean stages done {v['mean_stages_done']:.2f}")
    print(f"{'all':14s} {100 * out['success_rate']:.0f}%  (variant {args.variant}, T={cfg.temperature}, K={cfg.k}, "
          f"execute_steps={cfg.execute_steps})")
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    import shutil

    from physreflect_ros.bag.dataset import LoadReport, load_dataset
    from physreflect_ros.core.calibration import flagged_fraction, one_step_discrepancies, recalibrate_tau_delta
    from physreflect_ros.core.checkpoint import load_checkpoint, save_checkpoint
    from physreflect_ros.core.errors import CoreError
    from physreflect_ros.core.state_spec import StateSpecError

    if not args.model.is_dir():
        print(f"error: --model {args.model} is not a model directory (one holding checkpoint.pt)", file=sys.stderr)
        return 1
    src = args.model
    try:
        bundle = load_checkpoint(src / "checkpoint.pt")
        if bundle.tau_delta is None:
            print(f"error: {src / 'checkpoint.pt'} holds no tau_delta to recalibrate", file=sys.stderr)
            return 1
        rep = LoadReport()
        data, _ = load_dataset(args.data, bundle.state_spec, successful_only=not args.all_episodes, report=rep)
        for line in rep.lines():
            print(f"data {line}")
        old = bundle.tau_delta
        disc = one_step_discrepancies(bundle.build_forward(), data.states, data.actions, data.next_states)
        new = recalibrate_tau_delta(old, bundle.state_spec, disc, args.quantile)
    except (CoreError, StateSpecError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    before, after = flagged_fraction(old, bundle.state_spec, disc), flagged_fraction(new, bundle.state_spec, disc)
    bundle.tau_delta = new
    bundle.metrics = dict(bundle.metrics)
    if isinstance(bundle.metrics.get("final"), dict):
        # the final block reports the tolerance in force, so it follows the recalibration
        bundle.metrics["final"] = {**bundle.metrics["final"], "tau_delta": new.to_dict()}
    bundle.metrics["tau_delta_calibration"] = {
        "data": [str(p) for p in args.data], "transitions": len(data),
        "episodes": len(np.unique(data.episode_ids)), "successful_only": not args.all_episodes,
        "previous": old.to_dict(), "flagged_before": before, "flagged_after": after,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    if args.out.resolve() != src.resolve():
        for f in src.iterdir():
            if f.is_file() and f.name not in ("checkpoint.pt", "train_state.pt"):
                shutil.copy2(f, args.out / f.name)
    save_checkpoint(args.out / "checkpoint.pt", bundle)
    mpath = args.out / "metrics.json"
    metrics = json.loads(mpath.read_text()) if mpath.is_file() else {}
    metrics["tau_delta_calibration"] = bundle.metrics["tau_delta_calibration"]
    if isinstance(metrics.get("final"), dict):
        metrics["final"]["tau_delta"] = new.to_dict()
    mpath.write_text(json.dumps(metrics, indent=2, default=float))
    print(f"{len(data)} transitions of {bundle.metrics['tau_delta_calibration']['episodes']} episodes: "
          f"tau_delta global {old.global_:.4g} -> {new.global_:.4g}; steps flagged {100 * before:.1f}% -> "
          f"{100 * after:.1f}% (nominal {100 * (1 - new.quantile):.0f}%)  -> {args.out / 'checkpoint.pt'}")
    return 0


def _calibrate_policy(args: argparse.Namespace) -> int:

    from tqdm import tqdm

    from physreflect_ros.core.controller import ExecutionConfig
    from physreflect_ros.core.errors import CoreError
    from physreflect_ros.eval.errors import EvalConfigError
    from physreflect_ros.eval.policy_calibration import collect_policy_steps, fit_thresholds
    from physreflect_ros.eval.records import TASKS, jsonable
    from physreflect_ros.eval.runner import parse_names, parse_seeds
    from physreflect_ros.graph.factory import checkpoint_path, load_bundle, load_controller

    try:
        tasks = parse_names(args.tasks, TASKS, "task")
        seeds = parse_seeds(args.seeds)
        ctrl = load_controller(args.models, ExecutionConfig(variant="no_reflection"))
    except (CoreError, EvalConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    bar = tqdm(total=len(tasks) * len(seeds) * args.episodes, desc="policy episodes", unit="ep", file=sys.stderr)

    def tick(rec: dict[str, Any]) -> None:
        bar.set_postfix_str(f"{rec['task']} {'ok' if rec['success'] else 'fail'}", refresh=False)
        bar.update(1)

    try:
        data = collect_policy_steps(ctrl, tasks, seeds, args.episodes, progress=tick)
    finally:
        bar.close()
    if args.save_steps is not None:
        # the policy's own transitions and candidates: data for a backbone refit on the policy's states
        arr = data.arrays()
        args.save_steps.parent.mkdir(parents=True, exist_ok=True)
        np.savez(args.save_steps, **arr, candidates=np.stack(data.candidates),
                 success=np.array([data.episodes[int(e)]["success"] for e in arr["episode"]]))
    reports = {}
    for kind in ("full", "ct"):
        try:
            bundle = load_bundle(args.models, kind)
            fit = fit_thresholds(data, bundle, quantile=args.quantile, tau_e_quantile=args.tau_e_quantile)
        except CoreError as exc:
            print(f"error: {kind}: {exc}", file=sys.stderr)
            return 1
        rep = {**fit["report"], "previous_tau_e": bundle.tau_e, "seeds": list(seeds), "tasks": list(tasks),
               "episodes_per_task": args.episodes}
        bundle.tau_delta, bundle.tau_e = fit["tau_delta"], fit["tau_e"]
        bundle.metrics = {**dict(bundle.metrics), "policy_calibration": rep}
        if isinstance(bundle.metrics.get("final"), dict):
            bundle.metrics["final"] = {**bundle.metrics["final"], "tau_delta": fit["tau_delta"].to_dict(),
                                       "tau_e": fit["tau_e"]}
        dst = _write_model_dir(checkpoint_path(args.models, kind).parent, args.out / kind, bundle,
                               "policy_calibration", rep)
        reports[kind] = rep
        h, p = rep["held_out"], rep["held_out_previous"] or {}
        print(f"{kind}: tau_E {rep['previous_tau_e']:.4g} -> {rep['tau_e']:.4g} (held-out successful candidates "
              f"accepted {100 * rep['candidates_accepted_previous']:.0f}% -> "
              f"{100 * rep['candidates_accepted_held_out_successful']:.0f}%); steps flagged, held out: successful "
              f"{100 * p.get('successful', {}).get('flagged_share', float('nan')):.1f}% -> "
              f"{100 * h['successful']['flagged_share']:.1f}%, failed "
              f"{100 * p.get('failed', {}).get('flagged_share', float('nan')):.1f}% -> "
              f"{100 * h['failed']['flagged_share']:.1f}%  -> {dst / 'checkpoint.pt'}")
    if args.json:
        print(json.dumps(jsonable(reports)))
    return 0


def _write_model_dir(src: Path, dst: Path, bundle: Any, key: str, block: dict[str, Any]) -> Path:
    """dst/checkpoint.pt from the bundle, the other files of src copied, block added to metrics.json as key."""
    import shutil

    from physreflect_ros.core.checkpoint import save_checkpoint
    from physreflect_ros.eval.records import jsonable

    dst.mkdir(parents=True, exist_ok=True)
    if dst.resolve() != src.resolve():
        for f in src.iterdir():
            if f.is_file() and f.name not in ("checkpoint.pt", "train_state.pt"):
                shutil.copy2(f, dst / f.name)
    save_checkpoint(dst / "checkpoint.pt", bundle)
    mpath = dst / "metrics.json"
    doc = json.loads(mpath.read_text()) if mpath.is_file() else {}
    doc[key] = jsonable(block)
    mpath.write_text(json.dumps(doc, indent=2, default=float))
    return dst


def _policy_dataset(paths: list[Path]) -> Any:
    """TransitionDataset of policy_steps NPZ files (applied actions; episodes numbered apart per file)."""
    from physreflect_ros.core.dataset import TransitionDataset, concat

    parts = []
    for i, p in enumerate(paths):
        with np.load(p) as z:
            parts.append(TransitionDataset(z["states"], z["applied"], z["next_states"],
                                           z["episode"].astype(np.int64) + 1_000_000 * i, z["step"].astype(np.int64)))
    return concat(parts)


def _refit(args: argparse.Namespace) -> int:

    from physreflect_ros.core.errors import CoreError
    from physreflect_ros.core.refit import RefitConfig, refit_backbone
    from physreflect_ros.graph.factory import checkpoint_path, load_bundle, set_single_thread

    set_single_thread()
    try:
        data = _policy_dataset(args.data)
        cfg = RefitConfig(epochs=args.epochs, lr=args.lr)
    except (CoreError, OSError, KeyError) as exc:
        print(f"error: --data: {exc}", file=sys.stderr)
        return 2
    for kind in ("full", "ct"):
        try:
            bundle = load_bundle(args.models, kind)
            metrics = refit_backbone(bundle, data, cfg, log=print)
        except CoreError as exc:
            print(f"error: {kind}: {exc}", file=sys.stderr)
            return 1
        metrics["data"] = [str(p) for p in args.data]
        bundle.metrics = {**dict(bundle.metrics), "refit": metrics}
        dst = _write_model_dir(checkpoint_path(args.models, kind).parent, args.out / kind, bundle, "refit", metrics)
        b, a = metrics["before"], metrics["after"]
        print(f"{kind}: held-out forward MSE {b['forward_mse_normalized']:.4f} -> {a['forward_mse_normalized']:.4f}, "
              f"inverse {b['inverse_mse_normalized']:.4f} -> {a['inverse_mse_normalized']:.4f} (normalized units) -> "
              f"{dst / 'checkpoint.pt'}; "
              "thresholds are stale: run `train calibrate-policy` on it")
    return 0


def _toy(args: argparse.Namespace) -> int:
    import numpy as np

    from physreflect_ros.core.toy import ToyConfig, make_toy_dataset, toy_state_spec

    cfg = ToyConfig()
    rng = np.random.default_rng(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    spec = toy_state_spec(cfg.n_extra)
    make_toy_dataset(args.episodes, cfg, rng, random_fraction=args.random_fraction).save_npz(args.out / "mix.npz", spec)
    make_toy_dataset(max(1, args.episodes // 2), cfg, rng).save_npz(args.out / "hq.npz", spec)
    print(f"wrote {args.out / 'mix.npz'} and {args.out / 'hq.npz'}")
    return 0
