"""Evaluation: receding-horizon runner over parallel env workers, registered suites, reports, experts.

    from dit_policy.eval import evaluate, get_suite, list_suites
    suite = get_suite(list_suites()[0])
    report = evaluate(suite.expert(), suite.name, episodes_per_task=10, out_dir="eval_out")

Names are imported lazily so that env worker processes (which import this package) stay light.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Episode": "runner",
    "EpisodeResult": "runner",
    "EnvPool": "runner",
    "EnvWorkerError": "runner",
    "run_episodes": "runner",
    "evaluate": "suites",
    "resolve_tasks": "suites",
    "available_suites": "suites",
    "get_suite": "suites",
    "list_suites": "suites",
    "register_suite": "suites",
    "Suite": "suite",
    "EvalOptions": "suite",
    "wilson_interval": "metrics",
    "base_report": "metrics",
    "format_table": "report",
    "format_markdown": "report",
    "write_report": "report",
    "ExpertPolicy": "expert",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
