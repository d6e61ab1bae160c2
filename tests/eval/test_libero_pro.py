"""LIBERO-PRO's perturbed variants as evaluation kinds of the LIBERO suites (`dit_policy.envs.libero_pro`,
`dit-eval --perturb`): every variant task perturbs one base task, the instruction is the variant's own where it
rephrases or changes the task, renamed objects keep their base slot in the scene state, and the report has a
robustness table with ratios to the unperturbed evaluation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dit_policy.envs import libero_env as le
from dit_policy.eval.report import format_markdown
from dit_policy.eval.suite import EvalOptions
from dit_policy.eval.suites import get_suite

TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"


def _libero():
    pytest.importorskip("libero.libero", reason="needs pip install -e '.[libero]'")


def test_a_suite_without_perturbations_refuses_them() -> None:
    with pytest.raises(ValueError, match="perturbation"):
        get_suite("metaworld-mt10").check_options(EvalOptions(perturb=("lan",)))


def test_the_markdown_report_has_the_robustness_table() -> None:
    report = {"suite": "libero-object", "checkpoint": None, "seed": 0, "episodes_per_task": 2, "mean_success": 0.5,
              "ci95": [0.1, 0.9], "per_task": {"a": 1.0, "b": 0.0},
              "perturbations": {"lan": {"mean_success": 0.25, "ci95": [0.05, 0.7], "ratio": 0.5,
                                        "per_task": {"a": 0.5, "b": 0.0}}}}
    md = format_markdown(report)
    assert "## Robustness" in md and "| lan | 0.25 | [0.05, 0.70] | 0.50 |" in md and "| a | 1.00 | 0.50 |" in md


@pytest.mark.parametrize("suite", list(le.SUITES))
def test_every_variant_task_perturbs_one_base_task(suite: str) -> None:
    _libero()
    from dit_policy.envs import libero_pro as lp

    bench = le.SUITES[suite]
    names = lp.variants(bench)
    assert {"lan", "object", "swap", "task"} <= set(names) and any(n.startswith("with_") for n in names)
    base = dict(le.suite_tasks(suite))
    for name in ("lan", "swap", "task", "with_mug"):
        tasks = lp.variant_tasks(bench, name)
        assert set(tasks) == set(base)  # one variant task per base task
        for t, v in tasks.items():
            if name == "lan":  # rephrased: the bddl's words, never LIBERO's instruction
                assert v.instruction != base[t] and v.asks == t
            elif name in ("swap", "with_mug"):  # only the scene changes: the canonical instruction
                assert v.instruction == base[t] and v.asks == t
            else:  # a new task in the same scene: another base task's goal, or one no base task has
                assert v.asks != t
    with pytest.raises(ValueError, match="unknown or repeated"):
        lp.check_variants(bench, ["no_such_perturbation"])


def test_renamed_objects_keep_their_base_slot_in_the_scene_state() -> None:
    _libero()
    from dit_policy.envs import libero_pro as lp

    task = lp.variant_tasks("libero_object", "object")[TASK].task
    lenv = le.make_env("libero-object", lp.task_key("object", task), "scene")
    try:
        assert lenv.aliases["alphabet_soup_1"] == "bigger_alphabet_soup_1" and not lenv.unperceived
        state = le.reset(lenv, 0)
        pos, _ = le.scene_pose(state, "alphabet_soup_1")
        assert np.allclose(pos, lenv.obs["bigger_alphabet_soup_1_pos"], atol=1e-6)
    finally:
        lenv.env.close()
    lenv = le.make_env("libero-object", lp.task_key("with_mug", lp.variant_tasks("libero_object", "with_mug")[TASK].task),
                       "scene")
    try:
        assert lenv.unperceived == ["libero_mug_yellow_1"]  # a distractor has no slot
    finally:
        lenv.env.close()


def test_dit_eval_perturb_runs_each_variant_and_reports_ratios(tmp_path: Path) -> None:
    _libero()
    from dit_policy.eval import cli

    argv = ["--policy", "expert", "--suite", "libero-object", "--tasks", TASK, "--episodes-per-task", "1",
            "--workers", "1", "--no-heldout", "--no-swap", "--no-progress", "--perturb", "lan,task",
            "--out", str(tmp_path)]
    cli.run(argv)
    report = json.loads((tmp_path / "report.json").read_text())
    lan, task = report["perturbations"]["lan"], report["perturbations"]["task"]
    assert lan["instructions"][TASK] == "grab alphabet soup and put it into basket"
    assert task["instructions"][TASK] == "pick the cream cheese and place it in the basket"
    assert report["mean_success"] == 1.0 and lan["ratio"] == lan["mean_success"]  # the expert's ceiling
    kinds = {e["eval"]: e["env_task"] for e in report["episodes"]}
    assert kinds == {"main": TASK, "perturb:lan": f"lan/{TASK}", "perturb:task": f"task/{TASK}"}
    assert "## Robustness" in (tmp_path / "report.md").read_text()
    bad = list(argv)
    bad[bad.index("--episodes-per-task") + 1], bad[bad.index("--perturb") + 1] = "11", "with_diffpos_stick"
    with pytest.raises(SystemExit, match="'with_diffpos_stick' has 10 init states"):
        cli.run(bad)
