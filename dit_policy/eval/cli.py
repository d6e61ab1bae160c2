"""`dit-eval`: evaluate a checkpoint (or the scripted experts) on a language-conditioned suite.

    dit-eval --checkpoint runs/mt10/checkpoints/step_1000 --suite metaworld-mt10 --episodes-per-task 10 \
        --seed 0 --out runs/mt10/eval/step_1000
    dit-eval --policy expert --suite metaworld-mt10 --out /tmp/eval_expert    # the suite's upper bound
    dit-eval --policy expert --tasks reach-v3 --videos 2 --out /tmp/eval_videos  # + mp4s in OUT/videos/
    dit-eval --policy expert --suite ogbench-scene --tasks open_drawer,lock_window --episodes-per-task 5
    dit-eval --policy expert --suite ogbench-scene --calvin-chains 50 --out /tmp/eval_calvin  # + CALVIN chains
    dit-eval --policy expert --suite metaworld-wall3 --out /tmp/eval_wall   # + the routes around the wall
    dit-eval --policy expert --suite pusht --videos 2 --out /tmp/eval_pusht eval.video_size=128  # any option
    dit-eval --list-suites                                                    # the registered suites

Bad input (missing checkpoint, unknown suite or task, out-of-range counts) exits with one line
`dit-eval: error: ...` and no traceback. Top-level imports stay light: spawned env workers re-import
this module when it runs as `python -m dit_policy.eval.cli`.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any


def build_parser() -> argparse.ArgumentParser:
    """The dit-eval argument parser."""
    p = argparse.ArgumentParser(prog="dit-eval", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--checkpoint", help="checkpoint dir (model.safetensors + config.yaml + normalization.json)"
    )
    p.add_argument(
        "--policy",
        choices=("checkpoint", "expert"),
        default="checkpoint",
        help="'expert' evaluates the suite's scripted experts (its ceiling); needs no checkpoint",
    )
    from dit_policy.eval.suites import DEFAULT_SUITE, list_suites

    p.add_argument("--suite", default=DEFAULT_SUITE,
                   help=f"a registered suite: {', '.join(list_suites())} (default: {DEFAULT_SUITE}; "
                        f"--list-suites describes them)")
    p.add_argument("--list-suites", action="store_true",
                   help="print the registered suites (name, tasks, step limit, embodiment) and exit")
    p.add_argument("--episodes-per-task", type=int, default=None, help="episodes per task and evaluation (default: 10)")
    p.add_argument("--seed", type=int, default=None, help="evaluation seed in [0, 99) (default: 0)")
    p.add_argument("--out", help="directory for report.json, report.md and success.png (default: print only)")
    p.add_argument("--workers", type=int, default=None, help="env worker processes (default: 2)")
    p.add_argument("--max-concurrent", type=int, default=None,
                   help="most episodes in flight (default: the suite's, e.g. all of one evaluation, or fewer "
                        "where each env takes much memory)")
    p.add_argument("--no-heldout", action="store_true", help="skip the held-out paraphrase evaluation")
    p.add_argument("--no-swap", action="store_true", help="skip the instruction-swap check (suites with one)")
    p.add_argument("--no-chains", action="store_true", help="skip the instruction chains (suites with them)")
    p.add_argument(
        "--calvin-chains",
        type=int,
        nargs="?",
        const=50,
        default=None,
        metavar="N",
        help="also run N CALVIN-protocol chains of 5 subtasks (suites that have them; N is 50 when the flag "
        "has no value, CALVIN uses 1000); with --out they resume from OUT/calvin_chains.jsonl",
    )
    p.add_argument("--tasks", help="comma-separated subset of the suite's tasks, e.g. reach-v3,push-v3")
    p.add_argument(
        "--inference-steps",
        type=int,
        default=None,
        help="denoising steps (sets policy.num_inference_steps when the policy has it)",
    )
    p.add_argument(
        "--action-exec",
        type=int,
        default=None,
        help="actions executed per predicted chunk before replanning (sets policy.action_exec; "
        "1..policy.action_horizon; default: the checkpoint's)",
    )
    p.add_argument(
        "--guidance-scale",
        type=float,
        default=None,
        help="classifier-free guidance weight on the instruction (sets policy.guidance_scale; 1.0 = off; needs a "
        "policy trained with lang_dropout > 0; default: the checkpoint's)",
    )
    p.add_argument("--device", default=None, help="torch device for the policy (default: cuda if available)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.add_argument(
        "--videos",
        type=int,
        default=None,
        help="record the first K main episodes of each task as mp4 in OUT/videos/ (needs --out)",
    )
    p.add_argument(
        "--compile",
        action="store_true",
        help="torch.compile the denoising chunk and a frozen vision backbone (policy.compile_inference, "
        "policy.vision.compile): faster chunks after a one-time compile of ~1 min on a CPU",
    )
    p.add_argument(
        "--failure-videos",
        action="store_true",
        help="also record the first failed main episode of each task (run again) into OUT/videos/failures/",
    )
    p.add_argument(
        "--perturb",
        default="",
        help="also evaluate these perturbed variants of the suite, comma-separated, or 'all' (LIBERO suites: "
        "LIBERO-PRO's lan, object, swap, task, with_<distractor>), on the same init states",
    )
    p.add_argument(
        "--video-camera",
        default=None,
        help="camera of the videos (default: the policy's first, else the suite's)",
    )
    p.add_argument("overrides", nargs="*", metavar="eval.KEY=VALUE",
                   help="overrides of any evaluation option (the fields of EvalOptions, as a training config's "
                        "eval: section spells them), e.g. eval.video_size=128 eval.max_steps=300")
    return p


def _error(msg: str) -> SystemExit:
    return SystemExit(f"dit-eval: error: {msg}")


def _load_policy(args: argparse.Namespace, suite: Any) -> Any:
    """The policy to evaluate: the suite's scripted expert or `Policy.from_pretrained(--checkpoint)`."""
    if args.policy == "expert":
        return suite.expert()
    import torch

    from dit_policy.models.policy import Policy

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    try:
        policy = Policy.from_pretrained(args.checkpoint, device=device)
    except (FileNotFoundError, ValueError, KeyError) as e:
        raise _error(f"cannot load checkpoint '{args.checkpoint}': {type(e).__name__}: {e}") from None
    if args.compile:
        policy.cfg.compile_inference = True
        if policy.vision is not None and policy.vision.cfg.freeze == "all":
            policy.vision.cfg.compile = True
    if hasattr(policy, "eval"):
        policy.eval()
    return policy


def format_suites() -> str:
    """The `--list-suites` table: name, number of tasks, step limit and embodiment of every suite."""
    from dit_policy.eval.suites import get_suite, list_suites

    rows = [get_suite(name).describe() for name in list_suites()]
    header = {"name": "suite", "tasks": "tasks", "max_steps": "max_steps", "embodiment": "embodiment"}
    keys = list(header)
    widths = {k: max(len(str(r[k])) for r in [header, *rows]) for k in keys}
    return "\n".join("  ".join(str(r[k]).ljust(widths[k]) for k in keys).rstrip() for r in [header, *rows])


# dit-eval's flags -> the EvalOptions field each one sets (the others: `eval.KEY=VALUE` overrides)
FLAGS = {"episodes_per_task": "--episodes-per-task", "seed": "--seed", "out_dir": "--out", "workers": "--workers",
         "max_concurrent": "--max-concurrent", "heldout": "--no-heldout", "swap": "--no-swap", "chains": "--no-chains",
         "calvin_chains": "--calvin-chains", "tasks": "--tasks", "progress": "--no-progress", "videos": "--videos",
         "video_camera": "--video-camera", "perturb": "--perturb", "failure_videos": "--failure-videos"}


def options_from_args(args: argparse.Namespace, suite: Any) -> Any:
    """The EvalOptions of this run: the schema's defaults, then the flags given, then `eval.KEY=VALUE`
    overrides, validated once by `EvalOptions`; a bad value is one `_error` line naming its flag (or key)."""
    from dit_policy.eval.suite import EvalOptions
    from dit_policy.schema import ConfigError, build

    given = {"episodes_per_task": args.episodes_per_task, "seed": args.seed, "out_dir": args.out,
             "workers": args.workers, "max_concurrent": args.max_concurrent, "calvin_chains": args.calvin_chains,
             "videos": args.videos, "video_camera": args.video_camera,
             "tasks": args.tasks.split(",") if args.tasks else None,
             "heldout": False if args.no_heldout else None, "swap": False if args.no_swap else None,
             "chains": False if args.no_chains else None, "progress": False if args.no_progress else None,
             "failure_videos": True if args.failure_videos else None}
    if args.perturb:
        perturb = [p for p in args.perturb.split(",") if p]
        given["perturb"] = list(suite.perturbations()) if perturb == ["all"] else perturb
    given = {k: v for k, v in given.items() if v is not None}
    given["checkpoint"] = "expert" if args.policy == "expert" else str(Path(args.checkpoint).resolve())
    bad = [o for o in args.overrides if not o.startswith("eval.")]
    if bad:
        raise _error(f"override '{bad[0]}' must be eval.KEY=VALUE (a field of EvalOptions)")
    try:
        return build(EvalOptions, given, overrides=[o[len("eval."):] for o in args.overrides], prefix="eval.")
    except ConfigError as e:
        key, _, msg = str(e).partition("': ")
        key = key.removeprefix("config key 'eval.")
        raise _error(f"{FLAGS[key]} {msg}" if key in FLAGS else str(e)) from None


def run(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse args, evaluate, print the per-task table and write the report. Returns the report dict."""
    args = build_parser().parse_args(argv)
    from dit_policy.eval.suites import format_table, get_suite

    if args.list_suites:
        print(format_suites())
        return {}
    try:
        suite = get_suite(args.suite)
    except ValueError as e:
        raise _error(str(e)) from None
    if args.policy == "checkpoint":
        if not args.checkpoint:
            raise _error("--checkpoint DIR is required (or use --policy expert)")
        if not os.path.isdir(args.checkpoint):
            raise _error(f"checkpoint directory '{args.checkpoint}' does not exist")
    if args.inference_steps is not None and args.inference_steps < 1:
        raise _error(f"--inference-steps must be >= 1, got {args.inference_steps}")
    if args.action_exec is not None and args.action_exec < 1:
        raise _error(f"--action-exec must be >= 1, got {args.action_exec}")
    if args.action_exec is not None and args.policy == "expert":
        raise _error("--action-exec needs a checkpoint policy (the scripted experts act step by step)")
    if args.guidance_scale is not None and args.policy == "expert":
        raise _error("--guidance-scale needs a checkpoint policy")
    if args.out and os.path.exists(args.out) and not os.path.isdir(args.out):
        raise _error(f"--out '{args.out}' exists and is not a directory")
    options = options_from_args(args, suite)
    try:
        suite.resolve_tasks(options.tasks)
        suite.check_options(options)
    except ValueError as e:
        raise _error(str(e)) from None

    policy = _load_policy(args, suite)
    if args.inference_steps is not None:
        if hasattr(policy, "num_inference_steps"):
            policy.num_inference_steps = args.inference_steps
        else:
            print(
                f"dit-eval: warning: {type(policy).__name__} has no num_inference_steps; "
                f"--inference-steps {args.inference_steps} ignored",
                file=sys.stderr,
            )
    if args.action_exec is not None:
        try:
            policy.action_exec = args.action_exec
        except ValueError as e:
            raise _error(f"--action-exec: {e}") from None
    if args.guidance_scale is not None:
        try:
            policy.guidance_scale = args.guidance_scale
        except (ValueError, AttributeError) as e:
            raise _error(f"--guidance-scale: {e}") from None
    from dit_policy.eval.embodiment import use_embodiment

    try:
        with use_embodiment(policy, suite.policy_embodiment(policy)["name"]):
            pass
    except ValueError as e:
        raise _error(str(e)) from None
    report = suite.evaluate(policy, options)
    print(format_table(report))
    print(
        f"wall time: {report['wall_s']['total']:.1f} s"
        + (f"; report written to {args.out}" if args.out else "")
    )
    return report


def main(argv: list[str] | None = None) -> None:
    """Console entry point (`dit-eval`): exits 0 on success, with a one-line message on bad input or a known
    failure (an env worker that died, a renderer that cannot start, a full disk)."""
    import os

    from dit_policy.errors import ReportedError, one_line

    try:
        run(argv)
    except (ReportedError, OSError) as e:
        if os.environ.get("DIT_POLICY_DEBUG"):
            raise
        raise _error(one_line(e)) from None


if __name__ == "__main__":
    main()
