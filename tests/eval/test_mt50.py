"""MetaWorld MT50 (dit_policy.envs.metaworld_mt50): its 50 tasks and their instructions, each task's expert
class and env constructor (names resolved, no env built but one), its reset seeds, one cheap single-task
episode, single-route expert demos of a wall task, and the env workers' cap on idle envs. Never builds
`metaworld.MT50()` (about 47 s)."""

from __future__ import annotations

import difflib
from pathlib import Path

import numpy as np
import pytest
import torch

from data_tools.metaworld_gen import metaworld_suite
from data_tools.shards import read_dataset
from dit_policy.envs import metaworld_env as mw
from dit_policy.envs.metaworld_mt50 import MT50_INSTRUCTIONS, MT50_TASKS
from dit_policy.envs.metaworld_wall import WALL_TASKS
from dit_policy.eval import pool as env_pool
from dit_policy.eval.expert import ExpertPolicy, instruction_to_task
from dit_policy.eval.suites import get_suite, list_suites, resolve_tasks


def test_mt50_tasks_are_metaworlds_own_list() -> None:
    import metaworld.env_dict as env_dict  # the task list only: no benchmark object is built

    assert MT50_TASKS == tuple(env_dict.MT50_V3) and len(set(MT50_TASKS)) == 50
    assert resolve_tasks("metaworld-mt50") == MT50_TASKS == metaworld_suite("mt50").tasks()
    assert set(mw.MT10_TASKS) | set(WALL_TASKS) | set(MT50_INSTRUCTIONS) == set(MT50_TASKS)
    assert not set(MT50_INSTRUCTIONS) & (set(mw.MT10_TASKS) | set(WALL_TASKS))  # MT10/wall3 keep theirs


def test_instructions_cover_all_50_tasks_without_duplicates() -> None:
    texts = []
    for task in MT50_TASKS:
        train, heldout = mw.INSTRUCTIONS[task]
        assert len(train) >= 3 and len(heldout) >= 2, task
        assert all(t == t.strip().lower() and t for t in (*train, *heldout)), task
        texts += [*train, *heldout]
    assert len(texts) == len(set(texts))  # no paraphrase is shared by two tasks, or repeated in one
    assert set(instruction_to_task(MT50_TASKS).values()) == set(MT50_TASKS)


@pytest.mark.parametrize("task", sorted(MT50_INSTRUCTIONS))
def test_new_heldout_paraphrases_are_not_near_copies(task: str) -> None:
    """A held-out paraphrase is new wording: neither mostly the same characters nor mostly the same words
    as any train paraphrase (MT10's and the wall tasks' predate MT50 and are left as they were)."""
    train, heldout = MT50_INSTRUCTIONS[task]
    for h in heldout:
        for t in train:
            words_h, words_t = set(h.split()), set(t.split())
            assert difflib.SequenceMatcher(None, h, t).ratio() < 0.8, (h, t)
            assert len(words_h & words_t) / len(words_h | words_t) < 0.7, (h, t)


def test_every_task_resolves_an_expert_class_and_an_env_constructor() -> None:
    import metaworld.policies as policies
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    for task in MT50_TASKS:
        assert isinstance(getattr(policies, mw.expert_class_name(task), None), type), task
        assert callable(ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE.get(f"{task}-goal-observable")), task
    assert mw.expert_class_name("peg-insert-side-v3") == "SawyerPegInsertionSideV3Policy"  # the one exception
    # on the wall tasks MT50 runs MetaWorld's own expert, wall3 its two-route one
    for task in WALL_TASKS:
        assert type(mw.make_expert(task, routes=False)).__name__ == mw.expert_class_name(task)
        assert type(mw.make_expert(task)).__name__ == "RandomRouteExpert"


def test_seeds_are_distinct_below_2_32_and_mt10s_unchanged() -> None:
    corners = [(split, seed, ep) for split in ("train", "eval") for seed in (0, 98) for ep in (0, 9_999)]
    seeds = {(s, t, c): mw.episode_seed(s, sd, t, ep) for t in MT50_TASKS for c, (s, sd, ep) in
             enumerate(corners)}
    assert len(set(seeds.values())) == len(seeds) and max(seeds.values()) < 2**32
    train = {v for (s, _, _), v in seeds.items() if s == "train"}
    evals = {v for (s, _, _), v in seeds.items() if s == "eval"}
    assert not train & evals
    # every MT10 dataset was made with these: task index 9 of sorted MT10, episode 3, seed 1
    assert mw.episode_seed("train", 1, "window-open-v3", 3) == 1 * 10_000_000 + 9 * 1_000_000 + 3
    assert mw.episode_seed("eval", 0, "assembly-v3", 0) == 4_000_000_000 + 99 * 40 * 10_000


def test_one_single_task_env_runs_its_expert_to_success() -> None:
    task = "hammer-v3"
    env, expert = mw.make_env(task), mw.make_expert(task)
    obs = mw.reset(env, mw.episode_seed("eval", 0, task, 0))
    assert obs.shape == (39,) and obs.dtype == np.float32
    for _ in range(mw.max_episode_steps(task)):
        obs, ok = mw.step(env, expert.get_action(obs))
        if ok:
            break
    assert ok and np.isfinite(obs).all()


def test_the_registered_suite() -> None:
    suite = get_suite("metaworld-mt50")
    assert "metaworld-mt50" in list_suites() and suite.tasks() == MT50_TASKS and suite.generate_name == "mt50"
    assert suite.max_steps == mw.WALL_MAX_EPISODE_STEPS  # its tasks' longest limit, the wall tasks'
    assert suite.default_max_concurrent == 100 and not suite.route_experts
    assert all(suite.instructions(t) == mw.INSTRUCTIONS[t] for t in MT50_TASKS)
    assert isinstance(suite.expert(), ExpertPolicy)


def test_single_route_expert_policy_runs_metaworlds_wall_expert() -> None:
    task = "push-wall-v3"
    env = mw.make_env(task)
    state = mw.reset(env, mw.episode_seed("eval", 0, task, 0))
    text = mw.INSTRUCTIONS[task][1][0]  # a held-out paraphrase names the task too
    with pytest.raises(ValueError, match="MultimodalExpertPolicy"):  # the default refuses the wall tasks
        ExpertPolicy().predict_action_chunk({"state": torch.from_numpy(state)[None, None]}, [text])
    action = get_suite("metaworld-mt50").expert().predict_action_chunk(
        {"state": torch.from_numpy(state)[None, None]}, [text])  # (1, 1, 4)
    expected = mw.make_expert(task, routes=False).get_action(state.astype(np.float64))
    np.testing.assert_allclose(action[0, 0].numpy(), expected, rtol=1e-6, atol=1e-6)


def test_mt50_generation_uses_single_route_experts(tmp_path: Path) -> None:
    from data_tools.metaworld_gen import generate_metaworld

    tasks = ["reach-wall-v3", "coffee-button-v3"]
    manifest = generate_metaworld(tmp_path / "mt50", suite="mt50", episodes_per_task=1, workers=1,
                                  tasks=tasks, progress=False)
    _, episodes = read_dataset(tmp_path / "mt50")
    metas = sorted((e["meta"] for e in episodes.values()), key=lambda m: m["task"])
    assert [m["task"] for m in metas] == sorted(tasks)
    assert all(m["dataset"] == "metaworld_mt50" and "mode" not in m for m in metas)  # no route drawn
    assert all(m["instruction"] in mw.INSTRUCTIONS[m["task"]][0] for m in metas)
    assert manifest["instructions"]["coffee-button-v3"]["heldout"] == list(
        MT50_INSTRUCTIONS["coffee-button-v3"][1])
    assert "modes" not in manifest["provenance"]


class _Env:
    def __init__(self) -> None:
        self.closed = False

    def close(self) -> None:
        self.closed = True


def test_worker_drops_idle_envs_of_unused_tasks_past_the_cap(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(env_pool, "MAX_WORKER_ENVS", 6)
    free = {k: [_Env() for _ in range(3)] for k in ("a", "b", "c")}  # 9 idle envs
    envs = [e for pool in free.values() for e in pool]
    env_pool._drop_unused(free, {"c"}, 3, {})  # the reset needs 3 envs of task c: keep at most 3 others
    assert set(free) == {"c"} and sum(e.closed for e in envs) == 6
    free = {k: [_Env() for _ in range(2)] for k in ("a", "b")}
    env_pool._drop_unused(free, {"a"}, 2, {})  # 4 idle + 2 needed <= 6: nothing dropped
    assert {k: len(v) for k, v in free.items()} == {"a": 2, "b": 2}
    env_pool._drop_unused(free, {"a", "b"}, 10, {})  # every idle env is of a needed task: all kept
    assert not any(e.closed for pool in free.values() for e in pool)
