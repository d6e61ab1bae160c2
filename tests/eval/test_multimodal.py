"""The multimodal MetaWorld suite wall3: two-route experts, the route classifier, mode labels in generated
demos, the route report of `dit-eval --suite metaworld-wall3`, and the seeds of the old suites unchanged."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from data_tools.metaworld_gen import generate_metaworld
from data_tools.shards import read_dataset
from dit_policy.envs import metaworld_env as mw
from dit_policy.envs import metaworld_wall as wall
from dit_policy.eval import cli
from dit_policy.eval.expert import ExpertPolicy, MultimodalExpertPolicy
from dit_policy.eval.runner import noise_seed
from dit_policy.eval.suites import evaluate
from dit_policy.eval.suites.metaworld import build_episodes


def _line(*points: tuple[float, float, float], n: int = 20) -> np.ndarray:
    """A hand trajectory [T, 3] through `points`, n samples per segment."""
    segs = [np.linspace(a, b, n, endpoint=False) for a, b in zip(points[:-1], points[1:])]
    return np.concatenate([*segs, np.array(points[-1:])])


def _rollout(task: str, controller, seed: int) -> tuple[bool, str]:
    ok, _, route = mw.route_rollout(mw.make_env(task), task, controller, seed)
    return ok, route


def _coin(seed: int) -> str:
    """The route MultimodalExpertPolicy draws for the episode whose generator is seeded with `seed`."""
    generator = torch.Generator().manual_seed(seed)
    return wall.MODES[int(torch.randint(len(wall.MODES), (1,), generator=generator))]


def test_wall_geometry_matches_the_model() -> None:
    env = mw.make_env("reach-wall-v3")
    obs = mw.reset(env, 0)
    assert obs[2] - env.tcp_center[2] == pytest.approx(wall.HAND_TO_FINGERTIPS, abs=2e-3)
    body = env.model.body("wall")
    geom = next(env.model.geom(i) for i in range(env.model.ngeom) if env.model.geom_bodyid[i] == body.id)
    x, y, z = body.pos
    hx, hy, hz = geom.size
    assert (x - hx, x + hx, y, hy, z + hz) == pytest.approx(
        (wall.WALL.x_min, wall.WALL.x_max, wall.WALL.y, wall.WALL.half_thickness, wall.WALL.top), abs=1e-9
    )
    # the two routes' pass points are symmetric about the wall's centre: their mean heads into the wall
    assert (wall.PASS_X["left"] + wall.PASS_X["right"]) / 2 == pytest.approx(wall.WALL.x_center, abs=1e-12)


def test_classify_route_on_hand_made_trajectories() -> None:
    start, goal = (0.0, 0.60, 0.08), (0.0, 0.88, 0.08)
    assert wall.classify_route(_line(start, (-0.09, 0.67, 0.08), (-0.09, 0.83, 0.08), goal)) == "left"
    assert wall.classify_route(_line(start, (0.29, 0.67, 0.08), (0.29, 0.83, 0.08), goal)) == "right"
    assert wall.classify_route(_line(start, (0.05, 0.70, 0.25), goal)) == "over"
    assert wall.classify_route(_line(start, (0.10, 0.70, 0.08))) == "none"  # stops in front of the wall
    assert wall.classify_route(_line(start, (0.10, 0.80, 0.08))) == "none"  # "through" the wall: impossible
    # beside the wall but with the fingertips above its top: over, like MetaWorld's reach-wall expert
    assert wall.classify_route(_line(start, (-0.04, 0.70, 0.25), goal)) == "over"
    assert wall.classify_route(_line(start, (-0.04, 0.70, 0.15), (-0.04, 0.8, 0.15), goal)) == "left"
    # the crossing is interpolated between the states either side: (-0.2, 0.7) -> (0.0, 0.8) crosses at x=-0.1
    # (the first state past the plane, at x=0.0, is within the wall's span)
    assert wall.classify_route(np.array([[-0.2, 0.70, 0.05], [0.0, 0.80, 0.05]])) == "left"
    assert wall.classify_route(np.array([[-0.1, 0.70, 0.05], [0.1, 0.80, 0.05]])) == "none"  # crosses at x=0
    # only the first forward crossing counts: over the wall, back in front of it, then around the left end
    assert wall.classify_route(_line(start, (0.1, 0.8, 0.3), (-0.1, 0.7, 0.08), (-0.1, 0.85, 0.08))) == "over"
    with pytest.raises(ValueError, match=r"\[T, 3\]"):
        wall.classify_route(np.zeros((5, 2)))


def test_mode_frequencies_and_entropy() -> None:
    assert wall.normalized_entropy(["left", "right"] * 3) == pytest.approx(1.0, abs=1e-12)
    assert wall.normalized_entropy(["left"] * 4) == 0.0
    h = -(0.75 * math.log(0.75) + 0.25 * math.log(0.25)) / math.log(2)
    assert wall.normalized_entropy(["left"] * 3 + ["right"]) == pytest.approx(h, abs=1e-12)  # 0.811
    assert wall.normalized_entropy([]) == 0.0
    assert wall.mode_frequencies(["left", "none", "none", "over"]) == {
        "left": 0.25, "right": 0.0, "over": 0.25, "none": 0.5
    }
    with pytest.raises(ValueError, match="unknown route labels"):
        wall.mode_frequencies(["up"])


@pytest.mark.parametrize("task", wall.WALL_TASKS)
def test_both_routes_succeed_and_the_mode_average_fails(task: str) -> None:
    seed = mw.episode_seed("eval", 0, task, 0)
    for mode in wall.MODES:
        ok, route = _rollout(task, wall.WallExpert(task, mode), seed)
        assert ok and route == mode, (task, mode, ok, route)
    ok, route = _rollout(task, wall.ModeAverageExpert(task), seed)  # the two routes' mean: into the wall
    assert not ok and route == "none"


def test_episode_seeds_of_mt10_are_unchanged_and_wall_seeds_disjoint() -> None:
    def old(split: str, seed: int, task: str, ep: int) -> int:  # the formula every MT10 dataset was made with
        offset = {"train": 0, "eval": 10**9}[split]
        return offset + seed * 10**7 + sorted(mw.MT10_TASKS).index(task) * 10**6 + ep

    for split in ("train", "eval"):
        for task in mw.MT10_TASKS:
            assert mw.episode_seed(split, 3, task, 17) == old(split, 3, task, 17)
    wall_seeds = {mw.episode_seed(sp, s, t, e) for sp in ("train", "eval") for s in (0, 98)
                  for t in wall.WALL_TASKS for e in (0, 9999)}
    assert min(wall_seeds) >= 2 * 10**9 and max(wall_seeds) < 2**32  # above every MT10 seed, env.seed takes
    train = {mw.episode_seed("train", s, t, 0) for s in (0, 98) for t in wall.WALL_TASKS}
    assert max(train) < min(mw.episode_seed("eval", 0, t, 0) for t in wall.WALL_TASKS)
    assert mw.max_episode_steps("reach-v3") == 200 and mw.max_episode_steps("push-wall-v3") == 300


def test_generated_demos_record_routes_that_the_classifier_agrees_with(tmp_path: Path) -> None:
    root = tmp_path / "wall"
    manifest = generate_metaworld(root, suite="wall3", tasks=["reach-wall-v3"], episodes_per_task=6,
                                  workers=1, seed=0, progress=False)
    _, episodes = read_dataset(root)
    modes = [e["meta"]["mode"] for e in episodes.values()]
    assert len(modes) == 6 and set(modes) == set(wall.MODES)  # both routes among 6 coin flips of seed 0
    for e in episodes.values():
        assert e["meta"]["mode"] == wall.choose_mode(e["meta"]["seed"])  # picked from the episode's seed
        assert wall.classify_route(e["state"][:, :3]) == e["meta"]["mode"]
    prov = manifest["provenance"]
    assert prov["modes"]["reach-wall-v3"] == {m: modes.count(m) for m in wall.MODES}
    assert prov["mode_entropy"]["reach-wall-v3"] == pytest.approx(wall.normalized_entropy(modes), abs=1e-4)
    assert prov["mode_mismatch"] == {"reach-wall-v3": 0} and prov["max_episode_steps"] == 300


def test_mt10_demos_carry_no_mode(debug_data: Path) -> None:
    manifest, episodes = read_dataset(debug_data)
    assert all("mode" not in e["meta"] for e in episodes.values())
    assert "modes" not in manifest["provenance"] and manifest["provenance"]["max_episode_steps"] == 200


def test_multimodal_expert_policy_draws_one_route_per_episode() -> None:
    policy = MultimodalExpertPolicy()
    text = mw.INSTRUCTIONS["reach-wall-v3"][0][0]
    env = mw.make_env("reach-wall-v3")
    state = torch.from_numpy(mw.reset(env, 0))[None, None].repeat(2, 1, 1)  # (2, 1, 39)
    gens = [torch.Generator().manual_seed(s) for s in (1, 2)]
    expected = [_coin(s) for s in (1, 2)]
    first = policy.predict_action_chunk({"state": state}, [text, text], generator=gens)  # (2, 1, 4)
    assert [policy.route_of(g) for g in gens] == expected
    again = policy.predict_action_chunk({"state": state}, [text, text], generator=gens)
    torch.testing.assert_close(again, first, rtol=0, atol=0)  # same state, same route: the same action
    assert [policy.route_of(g) for g in gens] == expected  # kept, not redrawn
    with pytest.raises(ValueError, match="generator"):
        policy.predict_action_chunk({"state": state[:1]}, [text])
    with pytest.raises(ValueError, match="MultimodalExpertPolicy"):
        ExpertPolicy().predict_action_chunk({"state": state[:1]}, [text])


def test_wall3_report_has_route_frequencies_and_entropy(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "eval"
    report = cli.run(["--policy", "expert", "--suite", "metaworld-wall3", "--tasks", "reach-wall-v3",
                      "--episodes-per-task", "4", "--no-heldout", "--no-swap", "--workers", "2",
                      "--no-progress", "--out", str(out)])
    assert report["per_task"] == {"reach-wall-v3": 1.0} and report["max_steps"] == 300
    # the route of episode i is the coin its generator gave (noise_seed of the episode)
    episodes = build_episodes(["reach-wall-v3"], 4, 0)
    expected = [_coin(noise_seed(e)) for e in episodes]
    routes = [e["route"] for e in report["episodes"]]
    assert routes == expected
    block = report["modes"]["per_task"]["reach-wall-v3"]
    assert block["successes"] == 4 and block["failed"] == 0
    assert block["frequencies"] == wall.mode_frequencies(expected)
    assert block["entropy"] == pytest.approx(wall.normalized_entropy(expected), abs=1e-12)
    assert report["modes"]["mean_entropy"] == pytest.approx(block["entropy"], abs=1e-12)
    saved = json.loads((out / "report.json").read_text())
    assert saved["modes"]["per_task"]["reach-wall-v3"]["frequencies"] == block["frequencies"]
    md = (out / "report.md").read_text()
    assert "## Routes" in md and "| task | successes | left | right | over | none | entropy |" in md
    assert f"| reach-wall-v3 | 4 | {block['frequencies']['left']:.2f} |" in md
    assert "routes of successful rollouts" in capsys.readouterr().out


def test_mt10_report_has_no_route_fields() -> None:
    report = evaluate(ExpertPolicy(), tasks=["reach-v3"], episodes_per_task=1, workers=1, heldout=False,
                      swap=False, progress=False)
    assert "modes" not in report and all("route" not in e for e in report["episodes"])
    assert report["max_steps"] == 200


def test_multimodal_config_loads_and_names_the_suite() -> None:
    from dit_policy.config import load_config
    from dit_policy.eval.expert import MultimodalExpertPolicy
    from dit_policy.eval.suites import available_suites, get_suite

    root = Path(__file__).resolve().parents[2]
    cfg = load_config(root / "configs" / "multimodal.yaml")
    assert cfg.data.generate.enabled and cfg.data.generate.suite == "wall3"
    assert cfg.eval.suite == "metaworld-wall3" in available_suites()
    assert isinstance(get_suite(cfg.eval.suite).expert(), MultimodalExpertPolicy)  # the two-route experts
    assert cfg.eval.episodes_per_task >= 20 and cfg.policy.type == "dit"
    assert load_config(root / "configs" / "multimodal.yaml", ["policy.type=mlp_bc"]).policy.type == "mlp_bc"
    assert not isinstance(get_suite("metaworld-mt10").expert(), MultimodalExpertPolicy)
