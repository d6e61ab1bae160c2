"""The LIBERO failure classes (dit_policy.eval.failures) on hand-made scene trajectories, and their table in
report.md."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from dit_policy.envs import libero_env as le
from dit_policy.eval.failures import CLASSES, classify, failure_report
from dit_policy.eval.report import format_markdown

OBJ, BASKET, OTHER = "alphabet_soup_1", "basket_1", "ketchup_1"
T = 20


def _slot(name: str) -> int:
    return le.scene_slot(name).start


def _trajectory(obj: np.ndarray, other: np.ndarray | None = None, eef: np.ndarray | None = None) -> np.ndarray:
    """Scene states [T + 1, S]: the can along `obj` [T + 1, 3], the basket fixed at (0.3, 0, 0), ketchup at
    `other` (default: still at (-0.2, 0.1, 0)), the hand at `eef` (default: 0.3 m above the table)."""
    s = np.zeros((T + 1, le.embodiment("scene")["state_dim"]), np.float32)
    still = np.tile([-0.2, 0.1, 0.0], (T + 1, 1))
    for name, pos in ((OBJ, obj), (BASKET, np.tile([0.3, 0.0, 0.0], (T + 1, 1))),
                      (OTHER, still if other is None else other)):
        k = _slot(name)
        s[:, k] = 1.0
        s[:, k + 1:k + 4] = pos
        s[:, k + 7] = 1.0  # qw
    s[:, :3] = np.tile([0.0, 0.0, 0.3], (T + 1, 1)) if eef is None else eef
    return s


def _path(*points: tuple[float, float, float]) -> np.ndarray:
    """Piecewise-linear [T + 1, 3] through `points`, evenly in time."""
    pts = np.asarray(points, np.float64)
    t = np.linspace(0, len(pts) - 1, T + 1)
    return np.stack([np.interp(t, np.arange(len(pts)), pts[:, d]) for d in range(3)], axis=1)


@pytest.mark.parametrize("expected, trajectory", [
    ("wrong object", lambda: _trajectory(_path((0, 0, 0), (0, 0, 0)), other=_path((-0.2, 0.1, 0), (-0.2, 0.1, 0.1)))),
    ("grasp missed", lambda: _trajectory(_path((0, 0, 0), (0.05, 0, 0.01)))),  # pushed, never lifted
    ("timed out", lambda: _trajectory(_path((0, 0, 0), (0.1, 0, 0.2)), eef=_path((0, 0, 0.3), (0.1, 0, 0.22)))),
    ("placed wrong", lambda: _trajectory(_path((0, 0, 0), (0.15, 0, 0.2), (0.35, 0.05, 0.0)))),  # off the rim
    ("dropped", lambda: _trajectory(_path((0, 0, 0), (0.1, 0, 0.2), (0.12, 0, 0.0)))),  # fell on the way
])
def test_each_failure_class_from_its_trajectory(expected: str, trajectory) -> None:
    assert classify(trajectory(), OBJ, BASKET) == expected


def test_moving_the_target_and_another_object_is_not_a_wrong_object() -> None:
    both = _trajectory(_path((0, 0, 0), (0.1, 0, 0.2), (0.12, 0, 0.0)), other=_path((-0.2, 0.1, 0), (-0.1, 0.1, 0)))
    assert classify(both, OBJ, BASKET) == "dropped"
    with pytest.raises(ValueError, match="lack 'butter_1'"):
        classify(both, "butter_1", BASKET)


def test_the_failure_report_counts_per_task_and_the_markdown_shows_it() -> None:
    r = lambda task, ok, states: SimpleNamespace(task=task, env_task=task, success=ok, states=states)  # noqa: E731
    missed = _trajectory(_path((0, 0, 0), (0, 0, 0)))
    results = [r("a", True, None), r("a", False, missed), r("b", False, missed)]
    report, labels = failure_report(results, ["a", "b"], {"a": (OBJ, BASKET), "b": (OBJ, BASKET)})
    assert labels == [None, "grasp missed", "grasp missed"] and report["classes"] == list(CLASSES)
    assert report["per_task"]["a"]["grasp missed"] == 1 and report["total"]["grasp missed"] == 2
    with pytest.raises(ValueError, match="keep_states"):
        failure_report([r("a", False, None)], ["a"], {"a": (OBJ, BASKET)})
    md = format_markdown({"suite": "libero-object", "seed": 0, "episodes_per_task": 2, "mean_success": 1 / 3,
                          "ci95": [0.06, 0.79], "checkpoint": None, "per_task": {"a": 0.5, "b": 0.0},
                          "failures": report})
    assert "## Failures (main)" in md and "| a | 0 | 1 | 0 | 0 | 0 |" in md and "| all | 0 | 2 | 0 | 0 | 0 |" in md
