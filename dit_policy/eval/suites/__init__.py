"""The suite registry: every evaluation suite by name, one `register_suite` line each, imported on first use.

    from dit_policy.eval.suites import evaluate, get_suite, list_suites
    suite = get_suite("metaworld-mt10")        # the Suite object (dit_policy.eval.suite.Suite)
    report = evaluate(policy, "metaworld-mt10", episodes_per_task=10, out_dir="eval_out")

A suite lives in its own module (here, one file per suite) that defines `SUITE`, an instance of
`dit_policy.eval.suite.Suite` whose `name` is the registered name. `dit-eval --suite NAME`, `eval.suite`
in a training config and `dit-data generate NAME` all look suites up here. Registering a name twice is an
error, and an unknown name's error lists the known ones.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from dit_policy.eval.metrics import wilson_interval
from dit_policy.eval.report import format_table
from dit_policy.eval.suite import EvalOptions, Suite
from dit_policy.registry import Registry

if TYPE_CHECKING:
    from dit_policy.eval.runner import ChunkPolicy

__all__ = [
    "DEFAULT_SUITE",
    "EvalOptions",
    "Suite",
    "available_suites",
    "evaluate",
    "evaluation_phrasings",
    "format_table",
    "get_suite",
    "list_suites",
    "register_suite",
    "resolve_tasks",
    "wilson_interval",
]

_REGISTRY = Registry("suite")  # name -> module path defining SUITE, or the Suite itself
_LOADED: dict[str, Suite] = {}


def register_suite(name: str, target: str | Suite) -> None:
    """Register suite `name`: `target` is the module that defines `SUITE` (imported on first lookup) or a
    Suite object. ValueError if `name` is already registered."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"a suite name must be a non-empty string, got {name!r}")
    if name in _REGISTRY:
        raise ValueError(f"suite '{name}' is already registered (by {_REGISTRY.get(name)!r})")
    if isinstance(target, Suite) and target.name != name:
        raise ValueError(f"suite object {target!r} is named '{target.name}', not '{name}'")
    _REGISTRY.register(name, target)


def list_suites() -> list[str]:
    """The registered suite names, in registration order (nothing is imported)."""
    return _REGISTRY.names()


available_suites = list_suites  # the older name


def get_suite(name: str) -> Suite:
    """The Suite registered as `name`, its module imported on first use. ValueError for an unknown name (the
    message lists the known ones) or a module whose `SUITE` is missing or named otherwise."""
    if name in _LOADED:
        return _LOADED[name]
    target = _REGISTRY.get(name)  # ValueError naming the known suites
    if isinstance(target, Suite):
        suite = target
    else:
        suite = getattr(importlib.import_module(target), "SUITE", None)
        if not isinstance(suite, Suite):
            raise ValueError(f"suite module {target} defines no SUITE (a dit_policy.eval.suite.Suite)")
        if suite.name != name:
            raise ValueError(f"suite module {target} defines SUITE named '{suite.name}', registered as '{name}'")
    _LOADED[name] = suite
    return suite


def evaluation_phrasings() -> set[str]:
    """Every evaluation phrasing of every registered suite (`Suite.evaluation_phrasings`)."""
    return {text for name in list_suites() for text in get_suite(name).evaluation_phrasings()}


def resolve_tasks(suite: str, tasks: Any = None) -> tuple[str, ...]:
    """The tasks of suite `suite`, or the given subset of them; ValueError names an unknown suite or task."""
    return get_suite(suite).resolve_tasks(tasks)


def evaluate(policy: ChunkPolicy, suite: str | None = None, **options: Any) -> dict[str, Any]:
    """Evaluate `policy` on suite `suite` (default: DEFAULT_SUITE) with `EvalOptions(**options)`; return the
    report (see the suite's `evaluate`)."""
    s = get_suite(suite or DEFAULT_SUITE)
    opts = EvalOptions(**options)
    s.resolve_tasks(opts.tasks)
    s.check_options(opts)
    return s.evaluate(policy, opts)


# --- the registry: one line per suite -------------------------------------------------------------------
register_suite("metaworld-mt10", "dit_policy.eval.suites.mt10")
register_suite("metaworld-wall3", "dit_policy.eval.suites.wall3")
register_suite("metaworld-mt50", "dit_policy.eval.suites.mt50")
register_suite("ogbench-scene", "dit_policy.eval.suites.ogbench_scene")
register_suite("libero-object", "dit_policy.eval.suites.libero_object")
register_suite("libero-spatial", "dit_policy.eval.suites.libero_spatial")
register_suite("libero-goal", "dit_policy.eval.suites.libero_goal")
register_suite("libero-10", "dit_policy.eval.suites.libero_10")
register_suite("pusht", "dit_policy.eval.suites.pusht")

DEFAULT_SUITE = list_suites()[0]
