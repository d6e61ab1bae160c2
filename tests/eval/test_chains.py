"""Tests of the CALVIN-protocol chains on ogbench-scene (dit_policy.eval.chains): symbolic state, sampler,
scoring, resumable JSONL results, and one tiny oracle run through dit-eval."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("ogbench")

from dit_policy.envs import ogbench_env as og  # noqa: E402
from dit_policy.eval import chains as ch  # noqa: E402
from dit_policy.eval.runner import EpisodeResult  # noqa: E402

STATES = ch.all_states()


def _by_seed(seed: int) -> ch.SymbolicState:
    """A start state per reset seed without an env: cycles through every symbolic state."""
    return STATES[seed % len(STATES)]


def test_step_limit_is_calvins_twelve_seconds() -> None:
    assert ch.calvin_step_limit(30) == 360
    assert ch.calvin_step_limit(og.EMBODIMENT["fps"]) == 240  # 360 / 30 Hz * 20 Hz


def test_symbolic_state_round_trip_and_effects_agree_with_the_subtask_checks() -> None:
    assert len(STATES) == len(set(STATES)) == 180
    for s in STATES:
        rep = ch.representative(s)
        assert ch.symbolic_state(rep) == s
        for t in ch.feasible(s):
            assert not og.subtask_success(rep, t)  # a precondition: not already achieved
            after = ch.representative(ch.apply(s, t))
            assert og.subtask_success(after, t), (s, t)  # the effect achieves the subtask's own check
            assert t not in ch.feasible(ch.apply(s, t))
    # the preconditions of the env: a locked drawer does not move, the cube goes in only when the drawer is open
    locked = ch.SymbolicState("closed", "closed", False, True, "table")
    assert "open_drawer" not in ch.feasible(locked) and "open_window" in ch.feasible(locked)
    assert "put_cube_in_drawer" not in ch.feasible(locked)
    assert "put_cube_in_drawer" in ch.feasible(ch.apply(ch.apply(locked, "unlock_drawer"), "open_drawer"))


def test_enumeration_is_exactly_the_valid_sequences() -> None:
    """Depth-first enumeration == brute force over every ordered 5-subset (CALVIN's rejection sampler's support)."""
    for s in (STATES[0], ch.SymbolicState("ajar", "open", True, False, "in_drawer")):
        brute = {seq for seq in itertools.permutations(og.SUBTASKS, 5) if ch.is_valid_chain(s, seq)}
        assert set(ch.valid_chains(s)) == brute and len(ch.valid_chains(s)) == len(brute) > 0


def _preconditions_hold(start: ch.SymbolicState, subtasks: tuple[str, ...]) -> bool:
    """Step-by-step check written against the env's rule directly (not `is_valid_chain`)."""
    state = start
    for t in subtasks:
        if t not in og.feasible_subtasks(ch.representative(state)):
            return False
        key, value = ch.EFFECTS[t]
        state = ch.SymbolicState(**{**state.__dict__, key: value})
    return True


def test_sampled_chains_are_valid() -> None:
    specs = ch.plan_chains(120, seed=3, start_state=_by_seed)
    for spec in specs:
        assert len(spec.subtasks) == 5 and len(set(spec.subtasks)) == 5
        assert spec.start == _by_seed(spec.seed)
        assert _preconditions_hold(spec.start, spec.subtasks), spec
        assert spec.instructions == tuple(
            og.instructions(t)[spec.index % len(og.instructions(t))] for t in spec.subtasks
        )
    assert len({s.seed for s in specs}) == 120 and min(s.seed for s in specs) >= 1_000_000_000  # eval range
    assert len({s.subtasks for s in specs}) > 100  # a draw, not one fixed chain per state
    assert set(itertools.chain.from_iterable(s.subtasks for s in specs)) == set(og.SUBTASKS)


def test_a_chain_with_a_broken_precondition_is_invalid() -> None:
    s = ch.SymbolicState("closed", "closed", False, False, "table")
    assert not ch.is_valid_chain(s, ("open_drawer", "unlock_drawer", "lock_drawer", "unlock_window", "lock_window"))
    assert not ch.is_valid_chain(s, ("unlock_drawer", "lock_drawer", "unlock_drawer", "lock_window", "open_window"))
    assert ch.is_valid_chain(s, ("unlock_drawer", "open_drawer", "put_cube_in_drawer", "close_drawer", "lock_drawer"))


def test_seeded_draw_is_reproducible_and_prefix_stable() -> None:
    a = ch.plan_chains(40, seed=0, start_state=_by_seed)
    b = ch.plan_chains(40, seed=0, start_state=_by_seed)
    c = ch.plan_chains(40, seed=1, start_state=_by_seed)
    assert a == b
    assert [s.subtasks for s in a] != [s.subtasks for s in c] and a[0].seed != c[0].seed
    assert ch.plan_chains(10, seed=0, start_state=_by_seed) == a[:10]  # 10 chains = the first 10 of 40


def test_chain_seeds_are_disjoint_from_the_suites_other_episodes_and_its_demos() -> None:
    from dit_policy.eval.suites import get_suite

    suite = get_suite("ogbench-scene")
    calvin = {ch.chain_seed(0, i) for i in range(1000)}
    others = {s for t in suite.tasks() for s in suite.eval_seeds(t, 100) + suite.demo_seeds(t, 100)}
    others |= {s for k in og.EVAL_TASKS for s in suite.chain_seeds(k, 100)}
    assert len(calvin) == 1000 and not calvin & others
    assert ch.chain_seed(0, 999_999) < ch.chain_seed(1, 0)  # two evaluation seeds never share a reset seed


def test_start_states_come_from_the_real_reset_and_the_backend_resets_the_same_scene() -> None:
    from dit_policy.envs.ogbench_backend import SceneBackend, parse_reset_chain

    env = og.make_env()
    backend = SceneBackend()
    slot = backend.make_env(ch.env_task(["lock_drawer"]))
    try:
        for i in range(3):
            seed = ch.chain_seed(0, i)
            start = ch.reset_start_state(env, seed)
            scene = og.scene_state(env)
            assert start == ch.symbolic_state(scene)
            assert list(ch.feasible(start)) == og.feasible_subtasks(scene)  # the representative agrees
            ref = og.reset(env, seed)[0]
            backend.retarget(slot, ch.env_task(["move_cube_left", "lock_drawer"]))
            state = backend.reset(slot, seed)  # a reused env, no prerequisites: the reset's own scene
            np.testing.assert_allclose(state, ref, atol=1e-6)
            assert ch.symbolic_state(og.scene_state(slot.env)) == start
            backend.step(slot, np.zeros(5, np.float32))  # dirty the env before its next reset
    finally:
        env.close()
        slot.env.close()
    with pytest.raises(ValueError, match="unknown subtask"):
        parse_reset_chain("calvin:open_drawer,fly")
    assert parse_reset_chain("task1") is None


def _rec(subtasks: list[str], completed: int) -> dict[str, Any]:
    return {"subtasks": subtasks, "completed": completed}


def test_scoring_by_hand() -> None:
    a = ["unlock_drawer", "open_drawer", "put_cube_in_drawer", "close_drawer", "lock_drawer"]
    b = ["move_cube_left", "move_cube_right", "unlock_window", "open_window", "lock_window"]
    records = [_rec(a, 0), _rec(a, 1), _rec(b, 2), _rec(a, 5), _rec(b, 5)]
    out = ch.score(records)
    assert out["num_chains"] == 5 and out["avg_len"] == pytest.approx(13 / 5)
    sd = math.sqrt(sum((x - 2.6) ** 2 for x in (0, 1, 2, 5, 5)) / 4)
    half = 1.96 * sd / math.sqrt(5)
    assert out["avg_len_ci95"] == pytest.approx([2.6 - half, 2.6 + half])
    assert out["success_at"] == pytest.approx({"1": 0.8, "2": 0.6, "3": 0.4, "4": 0.4, "5": 0.4})
    per = out["per_subtask"]
    assert (per["unlock_drawer"]["attempts"], per["unlock_drawer"]["successes"]) == (3, 2)
    assert (per["open_drawer"]["attempts"], per["open_drawer"]["successes"]) == (2, 1)  # a's 2nd, done once
    assert (per["put_cube_in_drawer"]["attempts"], per["put_cube_in_drawer"]["successes"]) == (1, 1)
    assert (per["unlock_window"]["attempts"], per["unlock_window"]["successes"]) == (2, 1)  # b's 3rd, done once
    assert (per["lock_window"]["attempts"], per["lock_window"]["successes"]) == (1, 1)
    assert per["close_window"] == {"attempts": 0, "successes": 0, "rate": None}
    assert per["unlock_drawer"]["rate"] == pytest.approx(2 / 3)
    # the CI stays inside [0, 5]; one chain gives no interval
    assert ch.score([_rec(a, 5)] * 3)["avg_len_ci95"] == pytest.approx([5.0, 5.0])
    assert ch.score([_rec(a, 0), _rec(a, 5)])["avg_len_ci95"] == [0.0, 5.0]  # 2.5 +- 4.9, clipped
    assert ch.score([_rec(a, 4)])["avg_len_ci95"] == [0.0, 5.0]
    with pytest.raises(ValueError, match="completed"):
        ch.score([_rec(a, 6)])
    lines = ch.format_calvin({"protocol": "calvin", "chain_length": 5, "max_steps": 240, "fps": 20, **out})
    assert any("avg_len 2.60" in line for line in lines) and any("0.80  0.60  0.40" in line for line in lines)


class _FakeRunner:
    """Stands in for runner.run_episodes: records the episodes asked for, 'completes' a fixed count each."""

    def __init__(self, completed: int) -> None:
        self.completed = completed
        self.asked: list[Any] = []

    def __call__(self, policy, episodes, *, on_result=None, max_steps=None, **kw) -> list[EpisodeResult]:
        out = []
        for j, ep in enumerate(episodes):
            self.asked.append(ep)
            r = EpisodeResult(ep.task, ep.env_task, ep.instruction, ep.seed, self.completed == 5, 7,
                              completed=self.completed)
            on_result(j, r)
            out.append(r)
        return out


def test_resume_from_a_partly_written_file_with_a_torn_last_line(tmp_path: Path, monkeypatch) -> None:
    import dit_policy.eval.runner as runner

    specs = ch.plan_chains(5, seed=0, start_state=_by_seed)
    path = tmp_path / ch.RESULTS_FILE
    first = _FakeRunner(completed=2)
    monkeypatch.setattr(runner, "run_episodes", first)
    ch.run_chains(None, None, out_dir=tmp_path, specs=specs[:3], checkpoint="ckpt")  # chains 0..2 finish
    assert [ep.seed for ep in first.asked] == [s.seed for s in specs[:3]]
    lines = path.read_text().splitlines()
    assert len(lines) == 3 and json.loads(lines[1])["chain"] == 1 and json.loads(lines[1])["completed"] == 2
    # chain 1's record lost (never written), chain 3's write torn halfway
    torn = json.dumps({**json.loads(lines[0]), "chain": 3})[:40]
    path.write_text(lines[0] + "\n" + lines[2] + "\n" + torn)

    second = _FakeRunner(completed=5)
    monkeypatch.setattr(runner, "run_episodes", second)
    sec = ch.run_chains(None, None, out_dir=tmp_path, specs=specs, checkpoint="ckpt")
    assert [ep.seed for ep in second.asked] == [specs[i].seed for i in (1, 3, 4)]  # 0 and 2 were not redone
    assert sec["resumed"] == 2 and [r["chain"] for r in sec["chains"]] == [0, 1, 2, 3, 4]
    assert [r["completed"] for r in sec["chains"]] == [2, 5, 2, 5, 5] and sec["avg_len"] == pytest.approx(3.8)
    records = [json.loads(line) for line in path.read_text().splitlines()]  # every line whole again
    assert sorted(r["chain"] for r in records) == [0, 1, 2, 3, 4]
    ep = second.asked[0]
    assert ep.env_task == ch.env_task(specs[1].subtasks) and (ep.instruction, *ep.chain) == specs[1].instructions

    third = _FakeRunner(completed=0)
    monkeypatch.setattr(runner, "run_episodes", third)
    assert ch.run_chains(None, None, out_dir=tmp_path, specs=specs, checkpoint="ckpt")["resumed"] == 5
    assert third.asked == []
    # another evaluation's file (a different step limit or policy) is refused, not mixed in
    before = path.read_bytes() + b'{"chain": 9'  # a torn tail, left alone when the file is refused
    path.write_bytes(before)
    with pytest.raises(ValueError, match="belongs to another evaluation"):
        ch.run_chains(None, None, out_dir=tmp_path, specs=specs, checkpoint="ckpt", max_steps=100)
    assert path.read_bytes() == before and third.asked == []
    with pytest.raises(ValueError, match="belongs to another evaluation"):
        ch.run_chains(None, None, out_dir=tmp_path, specs=specs, checkpoint="other")


@pytest.mark.slow
def test_oracle_chains_through_dit_eval_and_resume(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Two chains with OGBench's oracles via `dit-eval --calvin-chains 2`; a rerun reads them back."""
    from dit_policy.eval import cli

    argv = ["--policy", "expert", "--suite", "ogbench-scene", "--tasks", "lock_window", "--episodes-per-task",
            "1", "--workers", "1", "--no-heldout", "--no-chains", "--no-progress", "--calvin-chains", "2",
            "--out", str(tmp_path)]
    report = cli.run(argv)
    calvin = report["calvin"]
    assert calvin["num_chains"] == 2 and calvin["resumed"] == 0 and calvin["max_steps"] == 240
    assert calvin["avg_len"] >= 4.0  # the oracles finish (nearly) every subtask
    assert sum(v["attempts"] for v in calvin["per_subtask"].values()) >= 9
    assert "CALVIN-protocol chains: 2 chains of 5" in capsys.readouterr().out
    assert json.loads((tmp_path / "report.json").read_text())["calvin"]["avg_len"] == calvin["avg_len"]
    assert "## CALVIN-protocol chains" in (tmp_path / "report.md").read_text()
    assert len((tmp_path / ch.RESULTS_FILE).read_text().splitlines()) == 2
    again = cli.run(argv)["calvin"]
    assert again["resumed"] == 2 and again["chains"] == calvin["chains"]
    assert len((tmp_path / ch.RESULTS_FILE).read_text().splitlines()) == 2
    with pytest.raises(SystemExit, match="has no CALVIN-protocol chains"):
        cli.run(["--policy", "expert", "--suite", "metaworld-mt10", "--calvin-chains", "2"])
