#!/usr/bin/env python3
"""Render the README's numbers from the committed reports, so that none of them is typed by hand.

README.md holds blocks of the form

    <!-- generated: NAME -->
    ...
    <!-- end generated -->

and this script rewrites what is between the markers from the committed files NAME stands for:

  results/<dir>   the results table of results/<dir>/results.json (what results/<dir>/report.md shows):
                  success per variant and task with Wilson 95% CIs, the task average with its bootstrap
                  CI, the paired difference to base, the command that made it and a link to the report
  status          the figures of the status line: results/main and results/disturb_push (full vs
                  base), models/full/metrics.json (what a discrepancy flag means), models/reflector/
                  metrics.json (Phase II)
  bench           the graph's reliability and scale-out figures: bench/soak.json (`physreflect
                  bench soak --json`) and bench/parallel_main.json (`physreflect bench parallel
                  --json` on the main table); measurements of the software, so not pipeline stages
  perception      docs/camera.md's table of the camera estimate's pose errors: bench/perception.json
                  and bench/perception_depth_noise.json (`physreflect bench perception --json`)

    python scripts/readme_tables.py           rewrite the blocks of README.md (and --readme docs/camera.md)
    python scripts/readme_tables.py --check   exit 1, with a diff, when a block differs from the reports

Standard library only (no torch, no rclpy), so it runs before `make setup` and in any test.
"""

from __future__ import annotations

import argparse
import difflib
import json
import re
import sys
import textwrap
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

BLOCK_RE = re.compile(
    r"(?P<open><!-- generated: (?P<name>[^>]*?) -->\n)(?P<body>.*?)(?P<close><!-- end generated -->)", re.S
)
OPEN_RE = re.compile(r"<!-- generated: ([^>]*?) -->")

LABELS = {
    "base": "base",
    "no_reflection": "no_reflection (-R)",
    "no_feasibility": "no_feasibility (-F)",
    "no_cycle_training": "no_cycle_training (-CT)",
    "full": "**full**",
    "expert": "scripted expert",
}


class ReadmeError(Exception):
    """A README block or the report it names cannot be rendered."""


def load_json(root: Path, rel: str) -> dict[str, Any]:
    path = root / rel
    if not path.is_file():
        msg = f"{rel}: not found under {root} (a README block names it; commit the report or drop the block)"
        raise ReadmeError(msg)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        msg = f"{rel}: not valid JSON ({exc})"
        raise ReadmeError(msg) from exc
    if not isinstance(data, dict):
        msg = f"{rel}: expected a JSON object, got {type(data).__name__}"
        raise ReadmeError(msg)
    return data


def _field(data: dict[str, Any], rel: str, *keys: str) -> Any:
    node: Any = data
    for i, key in enumerate(keys):
        if not isinstance(node, dict) or key not in node:
            msg = f"{rel}: missing {'.'.join(keys[: i + 1])} (expected the layout eval/report.py writes)"
            raise ReadmeError(msg)
        node = node[key]
    return node


def wrap(text: str, indent: str = "") -> str:
    """One paragraph at the README's line width (links and code spans have no spaces, so they stay whole)."""
    return textwrap.fill(
        text, width=100, subsequent_indent=indent, break_long_words=False, break_on_hyphens=False
    )


def pct(rate: float, digits: int = 1) -> str:
    return f"{100.0 * rate:.{digits}f}"


def points(diff: float) -> str:
    return f"{100.0 * diff:+.1f}"


def cell(stat: dict[str, Any], digits: int = 1) -> str:
    """A success rate with its 95% interval, in %, to the report's one decimal."""
    return f"{pct(stat['rate'], digits)} [{pct(stat['lo'], digits)}, {pct(stat['hi'], digits)}]"


def excludes_zero(stat: dict[str, Any]) -> bool:
    return bool(stat["lo"] > 0 or stat["hi"] < 0)


def diff_cell(stat: dict[str, Any]) -> str:
    """A paired difference in points with its bootstrap 95% CI."""
    return f"{points(stat['diff'])} [{points(stat['lo'])}, {points(stat['hi'])}]"


def render_results(root: Path, name: str) -> str:
    rel = f"{name}/results.json"
    data = load_json(root, rel)
    res = _field(data, rel, "results")
    tasks: list[str] = _field(res, rel, "tasks")
    rows: list[str] = _field(res, rel, "rows")
    success = _field(res, rel, "success")
    vs_base = res.get("vs_base", {})
    lines = [
        "```",
        str(_field(data, rel, "command")),
        "```",
        "",
        "| variant | " + " | ".join(tasks) + " | average | vs base (points) |",
        "|---" * (len(tasks) + 3) + "|",
    ]
    for row in rows:
        stats = _field(success, rel, row)
        cells = [cell(_field(stats, rel, task)) for task in tasks]
        avg = cell(_field(stats, rel, "average"))
        diff = diff_cell(vs_base[row]["average"]) if row in vs_base else "-"
        if row == "full":
            avg, diff = f"**{avg}**", f"**{diff}**"
        if row in vs_base and excludes_zero(vs_base[row]["average"]):
            diff += r" \*"
        lines.append(f"| {LABELS.get(row, row)} | " + " | ".join(cells) + f" | {avg} | {diff} |")
    sessions = data.get("sessions", [])
    wall = sum(float(s.get("wall_s", 0.0)) for s in sessions)
    machine = data.get("machine", {})
    execution = data.get("config", {}).get("execution", {})
    params = ", ".join(f"{k} {v}" for k, v in execution.items())
    lines += [
        "",
        wrap(f"Success in % of {res.get('episodes_per_cell', '?')} paired episodes per cell (the same scenes for "
        "every variant), Wilson 95% CI; average: unweighted over the tasks, bootstrap 95% CI; vs base: "
        r"paired bootstrap 95% CI, \* where it excludes 0. "
        f"{res.get('n_records', '?')} episodes in {wall:.0f} s on {machine.get('cpus_usable', '?')} "
        f"{machine.get('cpu_model', '?')} cores; decision parameters: {params}. "
        f"Full report, with the checkpoints' sha256 and the code's commit: [{name}/report.md]({name}/report.md)."),
    ]
    return "\n".join(lines) + "\n"


def _vs_base(root: Path, name: str, variant: str) -> str:
    rel = f"{name}/results.json"
    data = load_json(root, rel)
    return diff_cell(_field(data, rel, "results", "vs_base", variant, "average"))


def _rate(root: Path, name: str, variant: str) -> str:
    rel = f"{name}/results.json"
    data = load_json(root, rel)
    return pct(_field(data, rel, "results", "success", variant, "average", "rate")) + "%"


def render_status(root: Path) -> str:
    main, push = "results/main", "results/disturb_push"
    lines = [
        f"- [{main}]({main}/report.md), no disturbances: full {_rate(root, main, 'full')} vs base "
        f"{_rate(root, main, 'base')}, **{_vs_base(root, main, 'full')} points**; selection alone (-R) "
        f"{_vs_base(root, main, 'no_reflection')}, reflection alone (-F) {_vs_base(root, main, 'no_feasibility')}.",
        f"- [{push}]({push}/report.md), objects pushed at random steps: full {_rate(root, push, 'full')} vs "
        f"base {_rate(root, push, 'base')}, {_vs_base(root, push, 'full')} points; the scripted expert "
        f"{_rate(root, push, 'expert')}.",
    ]
    rel = "models/full/metrics.json"
    held = _field(load_json(root, rel), rel, "policy_calibration", "held_out")
    lines.append(
        f"- [{rel}]({rel}), thresholds fitted to the policy: a discrepancy is flagged on "
        f"{pct(held['successful']['flagged_share'])}% of the steps of held-out successful episodes and "
        f"{pct(held['failed']['flagged_share'])}% of failed ones."
    )
    rel = "models/reflector/metrics.json"
    final = _field(load_json(root, rel), rel, "final")
    ref = final.get("reflector_heldout_vs_physics") or _field(final, rel, "reflector_heldout")
    guided = (
        "a guided `policy.pt` was kept"
        if (root / "models/reflector/policy.pt").is_file()
        else "no `policy.pt`: the guidance-conditioned policy did not beat the original on held-out corrections"
    )
    lines.append(
        f"- [{rel}]({rel}), Phase II: learned reflector held-out accuracy {pct(ref['accuracy'])}% "
        f"against the physics teacher (majority token {pct(ref['majority_baseline'])}%); {guided}."
    )
    return "\n".join(wrap(line, "  ") for line in lines) + "\n"


def render_bench(root: Path) -> str:
    soak_rel, par_rel = "bench/soak.json", "bench/parallel_main.json"
    soak, par = load_json(root, soak_rel), load_json(root, par_rel)
    res = _field(soak, soak_rel, "result")
    mem = _field(res, soak_rel, "memory")
    growth = {n: m["growth_mb_per_h"] for n, m in mem.items() if m.get("growth_mb_per_h") is not None}
    worst = max(growth, key=lambda n: growth[n]) if growth else "none"
    rss = ", ".join(f"{n} {growth[n]:+.1f}" for n in sorted(growth))
    # the recorder's own counts, or an independent count of the bag where the soak recorded them
    counted = soak.get("bag_check") or res
    pres = _field(par, par_rel, "result")
    same = "identical" if pres["identical_records"] else "NOT identical"
    lines = [
        f"- [{soak_rel}]({soak_rel}), `{soak['command']}`: {res['episodes']} episodes in "
        f"{res['wall_s'] / 60:.0f} min through one recorded graph, {res['hangs']} hangs, {counted['messages']} "
        f"messages recorded and {counted['lost']} lost; RSS growth after warm-up, MB per hour: {rss} (largest: "
        f"{worst}).",
        f"- [{par_rel}]({par_rel}), `{par['command']}`: the main table's {pres['episodes']} episodes on a "
        f"local {pres['ray_cpus']}-CPU Ray instance in {pres['ray_wall_s']:.0f} s against {pres['local_wall_s']:.0f} "
        f"s on {pres['local_workers']} local workers ({pres['ratio_ray_to_local']:.2f}x), episode records "
        f"{same}.",
    ]
    return "\n".join(wrap(line, "  ") for line in lines) + "\n"


def _f(v: float | None, nd: int = 1) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def render_perception(root: Path) -> str:
    """docs/camera.md's table: bench/perception.json, per task, and the depth-noise run's range (links from docs/)."""
    rel, noisy_rel = "bench/perception.json", "bench/perception_depth_noise.json"
    res, noisy = load_json(root, rel), load_json(root, noisy_rel)
    st = _field(res, rel, "settings")
    lines = [
        wrap(f"[{rel}](../{rel}), `{res['command']}` ({st['width']}x{st['height']}, noisy-expert episodes, seed "
             f"{st['seed']}):"),
        "",
        "| task | in view: position mm, median / p95 | orientation deg, median / p95 | held: position mm, median / "
        "p95 | slot object lost, % of steps | detection + track ms, median / p95 | rendering ms |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in _field(res, rel, "tasks"):
        fr, he = r["fresh"], r["held"]
        lines.append(
            f"| {r['task']} | {_f(fr['pos_mm_median'])} / {_f(fr['pos_mm_p95'])} | {_f(fr['rot_deg_median'])} / "
            f"{_f(fr['rot_deg_p95'])} | {_f(he['pos_mm_median'])} / {_f(he['pos_mm_p95'])} (n {he['n']}) | "
            f"{100 * r['lost_slot_share']:.1f} | {_f(r['perception_ms_median'])} / {_f(r['perception_ms_p95'])} | "
            f"{_f(r['render_ms_median'], 0)} |"
        )
    nt = _field(noisy, noisy_rel, "tasks")
    med = [r["fresh"]["pos_mm_median"] for r in nt]
    p95 = [r["fresh"]["pos_mm_p95"] for r in nt]
    lines += ["", wrap(
        f"With depth noise of {noisy['settings']['depth_noise'] * 1000:.0f} mm at 1 m ([{noisy_rel}](../{noisy_rel}), "
        f"`{noisy['command']}`), the in-view position error per task is a median of {min(med):.1f}-{max(med):.1f} mm "
        f"and a p95 of {min(p95):.1f}-{max(p95):.1f} mm.", "")]
    return "\n".join(lines) + "\n"


def renderer(name: str) -> Callable[[Path], str]:
    if name == "status":
        return render_status
    if name == "bench":
        return render_bench
    if name == "perception":
        return render_perception
    if re.fullmatch(r"results/[A-Za-z0-9_.-]+", name):
        return lambda root: render_results(root, name)
    msg = f"unknown generated block {name!r} (known: 'results/<dir>', 'status', 'bench', 'perception')"
    raise ReadmeError(msg)


def render_readme(text: str, root: Path = ROOT) -> str:
    """`text` with every generated block re-rendered from the reports under `root`."""
    opened = OPEN_RE.findall(text)
    blocks = list(BLOCK_RE.finditer(text))
    if len(opened) != len(blocks):
        msg = f"{len(opened)} '<!-- generated: ... -->' markers but {len(blocks)} closed by '<!-- end generated -->'"
        raise ReadmeError(msg)
    out, pos = [], 0
    for m in blocks:
        out += [text[pos : m.start("body")], renderer(m.group("name").strip())(root)]
        pos = m.start("close")
    out.append(text[pos:])
    return "".join(out)


def stale_blocks(text: str, root: Path = ROOT) -> list[str]:
    """Names of the blocks whose text differs from what the reports say."""
    fresh = {m.group("name"): m.group("body") for m in BLOCK_RE.finditer(render_readme(text, root))}
    return [m.group("name") for m in BLOCK_RE.finditer(text) if fresh[m.group("name")] != m.group("body")]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true", help="do not write; exit 1 when a block is stale")
    parser.add_argument("--readme", type=Path, default=ROOT / "README.md", help="the file to render (README.md)")
    parser.add_argument("--root", type=Path, default=ROOT, help="where results/ and models/ are (the repo root)")
    args = parser.parse_args(argv)
    try:
        text = args.readme.read_text()
        new = render_readme(text, args.root)
        if not BLOCK_RE.search(text):
            msg = f"{args.readme}: no '<!-- generated: ... -->' block"
            raise ReadmeError(msg)
    except (OSError, ReadmeError) as exc:
        print(f"readme_tables: {exc}", file=sys.stderr)
        return 2
    if new == text:
        if not args.check:
            print(f"{args.readme}: up to date")
        return 0
    if args.check:
        names = ", ".join(stale_blocks(text, args.root))
        print(
            f"{args.readme}: the generated block(s) {names} differ from the committed reports "
            "(edited by hand, or the report changed). Regenerate with `make readme` "
            "(python scripts/readme_tables.py); the difference:",
            file=sys.stderr,
        )
        diff = difflib.unified_diff(text.splitlines(True), new.splitlines(True), "README (as is)", "from the reports")
        sys.stderr.writelines(diff)
        return 1
    args.readme.write_text(new)
    print(f"{args.readme}: rewrote {len(BLOCK_RE.findall(text))} generated block(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
