"""Render an evaluation report dict (see `suites.evaluate`): console table, markdown, JSON, bar chart.

Files are written atomically (to a temporary name, then renamed), so an interrupted write never leaves
a half-written report in place of an earlier one.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def _columns(report: dict[str, Any]) -> list[tuple[str, float, float | None, float | None]]:
    """Rows (task, success, held-out success or None, swap still-does-task rate or None)."""
    heldout = (report.get("heldout") or {}).get("per_task", {})
    swap = (report.get("instruction_swap") or {}).get("per_task", {})
    return [(t, s, heldout.get(t), swap.get(t)) for t, s in report["per_task"].items()]


def _mean_row(report: dict[str, Any]) -> tuple[str, float, float | None, float | None]:
    heldout = report.get("heldout") or {}
    swap = report.get("instruction_swap") or {}
    return ("mean", report["mean_success"], heldout.get("mean_success"), swap.get("still_does_scene_task"))


def _title(report: dict[str, Any]) -> str:
    lo, hi = report["ci95"]
    name = Path(report["checkpoint"]).name if report.get("checkpoint") else "policy"
    return (
        f"{name} on {report['suite']} (seed {report['seed']}, {report['episodes_per_task']} ep/task): "
        f"mean success {report['mean_success']:.3f}, 95% CI [{lo:.3f}, {hi:.3f}]"
    )


def format_table(report: dict[str, Any]) -> str:
    """Plain-text per-task table for the console: task | success | held-out | swap-still-does-A."""
    header = ("task", "success", "held-out", "swap-still-does-A")
    rows = [(t, _fmt(s), _fmt(h), _fmt(w)) for t, s, h, w in [*_columns(report), _mean_row(report)]]
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(4)]

    def line(r: tuple[str, ...]) -> str:
        return "  ".join([r[0].ljust(widths[0]), *(c.rjust(w) for c, w in zip(r[1:], widths[1:]))])

    sep = "-" * len(line(header))
    out = [_title(report), line(header), sep, *map(line, rows[:-1]), sep, line(rows[-1])]
    from dit_policy.eval.chains import format_calvin

    lines = _chain_lines(report, markdown=False) + format_calvin(report.get("calvin"), markdown=False)
    return "\n".join(out + lines + _swap_lines(report, markdown=False) + _route_lines(report, markdown=False)
                     + _failure_lines(report, markdown=False) + _perturbation_lines(report, markdown=False))


def _chain_lines(report: dict[str, Any], markdown: bool) -> list[str]:
    """Chain results (ogbench-scene): per task the mean subtasks completed in a row and task success."""
    chains = report.get("chains")
    if not chains:
        return []
    rows = [
        (t, f"{c['avg_len']:.2f}/{len(c['subtasks'])}", _fmt(c["success"]))
        for t, c in chains["per_task"].items()
    ]
    rows.append(("mean", f"{chains['avg_len']:.2f}", _fmt(chains["success"])))
    if markdown:
        lines = ["", "## Chains", "", "| task | avg_len | success |", "|---|---:|---:|"]
        return lines + [f"| {t} | {a} | {s} |" for t, a, s in rows]
    return ["", "chains: task  avg_len  success", *(f"  {t}  {a}  {s}" for t, a, s in rows)]


def _route_lines(report: dict[str, Any], markdown: bool) -> list[str]:
    """Routes of the main rollouts (multimodal suites, `dit_policy.eval.routes`): per task the route
    frequencies and normalized entropy of the successful rollouts, and the routes of the failed ones."""
    modes = report.get("modes")
    if not modes:
        return []
    labels = modes["labels"]

    def failed(v: dict[str, Any]) -> str:
        return ", ".join(f"{lab} {v['failed_frequencies'][lab]:.2f}" for lab in labels
                         if v["failed_frequencies"][lab] > 0) or "-"

    rows = [
        (t, str(v["successes"]), *(_fmt(v["frequencies"][lab]) for lab in labels), _fmt(v["entropy"]),
         str(v["failed"]), failed(v))
        for t, v in modes["per_task"].items()
    ]
    if markdown:
        lines = [
            "", "## Routes", "",
            "Route of each main rollout: where the hand first crosses the wall's plane (left or right of the "
            "wall, over it, or none: it never got past). Frequencies and entropy are over the successful "
            f"rollouts; entropy = H / log {len(modes['modes'])} (1: an even split over the demos' routes "
            f"{', '.join(modes['modes'])}). Mean entropy over tasks: {modes['mean_entropy']:.2f}.", "",
            f"| task | successes | {' | '.join(labels)} | entropy | failed | failed routes |",
            "|---|---:|" + "---:|" * len(labels) + "---:|---:|---|",
        ]
        return lines + ["| " + " | ".join(r) + " |" for r in rows]
    header = (f"routes of successful rollouts (task  successes  {'  '.join(labels)}  entropy  failed  "
              "failed routes)")
    return ["", header, *("  " + "  ".join(r) for r in rows), f"  mean entropy {modes['mean_entropy']:.2f}"]


def _failure_lines(report: dict[str, Any], markdown: bool) -> list[str]:
    """Failed episodes by class (LIBERO on scene states, `dit_policy.eval.failures`): per task and in all."""
    out = []
    for key, what in (("failures", "main"), ("failures_heldout", "held-out paraphrases")):
        f = report.get(key)
        if not f:
            continue
        classes = f["classes"]
        rows = [(t, *(str(c[k]) for k in classes)) for t, c in f["per_task"].items() if sum(c.values())]
        rows.append(("all", *(str(f["total"][k]) for k in classes)))
        if markdown:
            out += ["", f"## Failures ({what})", "", f"| task | {' | '.join(classes)} |",
                    "|---|" + "---:|" * len(classes), *(f"| {' | '.join(r)} |" for r in rows)]
        else:
            out += ["", f"failures ({what}): task  {'  '.join(classes)}", *(f"  {'  '.join(r)}" for r in rows)]
    return out


def _swap_lines(report: dict[str, Any], markdown: bool) -> list[str]:
    """The shared-scene instruction swap (suites whose swap also checks the told task, e.g. ogbench-scene):
    per scene task A, the task B it was told, how often B was done and how often A was done anyway."""
    swap = report.get("instruction_swap") or {}
    if "followed" not in swap:
        return []
    rows = [(a, b, _fmt(swap["followed_per_task"][a]), _fmt(swap["per_task"][a])) for a, b in swap["told"].items()]
    rows.append(("mean", "", _fmt(swap["followed"]), _fmt(swap["still_does_scene_task"])))
    if markdown:
        return ["", "## Instruction swap in the shared scene", "",
                "Task A's scenes (its prerequisites set), task B's instruction: followed = B's success condition "
                "reached; still does A = A's reached instead (the same scenes, run again).", "",
                "| scene of A | told B | followed | still does A |", "|---|---|---:|---:|",
                *(f"| {' | '.join(r)} |" for r in rows)]
    return ["", f"instruction swap (A's scene, B's instruction): followed {rows[-1][2]}, still does A {rows[-1][3]}"]


def _perturbation_lines(report: dict[str, Any], markdown: bool) -> list[str]:
    """Robustness (suites with perturbed variants, e.g. LIBERO-PRO): success per perturbation with its CI and
    ratio to the unperturbed evaluation, then per task."""
    perturbed = report.get("perturbations")
    if not perturbed:
        return []
    lo, hi = report["ci95"]
    rows = [("none", _fmt(report["mean_success"]), f"[{lo:.2f}, {hi:.2f}]", "1.00")]
    for name, p in perturbed.items():
        rows.append((name, _fmt(p["mean_success"]), f"[{p['ci95'][0]:.2f}, {p['ci95'][1]:.2f}]", _fmt(p["ratio"])))
    names = list(perturbed)
    per_task = [(t, _fmt(s), *(_fmt(perturbed[n]["per_task"].get(t)) for n in names))
                for t, s in report["per_task"].items()]
    if markdown:
        return ["", "## Robustness (perturbed variants)", "",
                "Each perturbation on the same init states as the main evaluation; ratio = its success / the "
                "unperturbed success.", "", "| perturbation | success | 95% CI | ratio |", "|---|---:|---:|---:|",
                *(f"| {' | '.join(r)} |" for r in rows), "",
                f"| task | none | {' | '.join(names)} |", "|---|" + "---:|" * (len(names) + 1),
                *(f"| {' | '.join(r)} |" for r in per_task)]
    return ["", "robustness: perturbation  success  95% CI  ratio", *(f"  {'  '.join(r)}" for r in rows)]


def format_markdown(report: dict[str, Any]) -> str:
    """Markdown report: a title line and the table task | success | held-out | swap-still-does-A."""
    lines = [
        f"# {_title(report)}",
        "",
        "swap-still-does-A: fraction of episodes in task A's scene, given the next task's instruction, "
        "that still reach A's success condition (lower is better for a language-following policy).",
        "",
        "| task | success | held-out | swap-still-does-A |",
        "|---|---:|---:|---:|",
    ]
    for t, s, h, w in _columns(report):
        lines.append(f"| {t} | {_fmt(s)} | {_fmt(h)} | {_fmt(w)} |")
    _, s, h, w = _mean_row(report)
    lines.append(f"| **mean** | **{_fmt(s)}** | **{_fmt(h)}** | **{_fmt(w)}** |")
    lines += _swap_lines(report, markdown=True)
    lines += _chain_lines(report, markdown=True)
    from dit_policy.eval.chains import format_calvin

    lines += format_calvin(report.get("calvin"), markdown=True)
    lines += _route_lines(report, markdown=True)
    lines += _failure_lines(report, markdown=True)
    lines += _perturbation_lines(report, markdown=True)
    if report.get("wall_s"):
        lines += ["", "wall time (s): " + ", ".join(f"{k} {v:.1f}" for k, v in report["wall_s"].items())]
    if report.get("failure_videos"):
        lines += ["", "## Failure videos", "", "The first failed main episode of each task, run again and recorded "
                  "(each file is named with the replay's own outcome).", ""]
        lines += [f"- {task}: [{Path(p).stem.rsplit('__', 1)[-1]}]({p})" for task, p in report["failure_videos"].items()]
    if report.get("videos"):
        lines += ["", "## Videos", ""]
        for task, paths in report["videos"].items():
            links = ", ".join(
                f"[{Path(p).stem.split('__')[1]} {Path(p).stem.rsplit('__', 1)[-1]}]({p})" for p in paths
            )
            lines.append(f"- {task}: {links}")
    return "\n".join(lines) + "\n"


def plot_success(report: dict[str, Any], path: str | os.PathLike[str]) -> None:
    """Per-task success bar chart (main and held-out bars per task, a mean line) saved as PNG via Agg."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # no pyplot: no global backend state
    from matplotlib.figure import Figure

    rows = _columns(report)
    x = np.arange(len(rows))
    has_heldout = any(h is not None for _, _, h, _ in rows)
    width = 0.4 if has_heldout else 0.7
    fig = Figure(figsize=(max(6.0, 0.8 * len(rows) + 2), 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    main_x = x - width / 2 if has_heldout else x
    ax.bar(main_x, [s for _, s, _, _ in rows], width, label="train instructions", color="tab:blue")
    if has_heldout:
        ax.bar(x + width / 2, [h or 0.0 for _, _, h, _ in rows], width, label="held-out", color="tab:orange")
    ax.axhline(report["mean_success"], color="k", ls="--", lw=1, label=f"mean {report['mean_success']:.2f}")
    ax.set_xticks(x, [t.removesuffix("-v3") for t, _, _, _ in rows], rotation=35, ha="right", fontsize=8)
    ax.set_ylim(0, 1.2)  # headroom for the legend above the bars
    ax.set_ylabel("success rate")
    ax.set_title(_title(report), fontsize=8)
    ax.legend(fontsize=8, loc="upper center", ncol=3, frameon=False)
    _atomic(Path(path), lambda tmp: fig.savefig(tmp, format="png", dpi=120))


def _atomic(path: Path, write: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_report(report: dict[str, Any], out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Write report.json, report.md and success.png into `out_dir` (created). Returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "report.json", "md": out / "report.md", "png": out / "success.png"}
    text = json.dumps(report, indent=2) + "\n"
    _atomic(paths["json"], lambda tmp: tmp.write_text(text))
    md = format_markdown(report)
    _atomic(paths["md"], lambda tmp: tmp.write_text(md))
    plot_success(report, paths["png"])
    return paths
