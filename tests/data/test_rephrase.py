"""Training-time rephrasing (`data.rephrase`, dit_policy/data/rephrase.py): deterministic rewrites that never
equal, nor come within one word of, any evaluation phrasing of any registered suite."""

from __future__ import annotations

import random

import pytest

from dit_policy.data.rephrase import Rephraser, normalize, rephrasings
from dit_policy.eval.suites import evaluation_phrasings, get_suite, list_suites


def test_rewrites_are_new_distinct_and_the_same_on_every_call() -> None:
    text = "pick up the ketchup and place it in the basket"
    out = rephrasings(text, 12)
    assert len(out) == 12 and len({normalize(o) for o in out}) == 12 and normalize(text) not in map(normalize, out)
    assert out == rephrasings(text, 12)  # a function of the text alone


def test_an_excluded_phrasing_and_its_one_word_neighbours_are_never_produced() -> None:
    text = "pick up the ketchup"
    free = {normalize(o) for o in rephrasings(text, 200)}
    assert {"grab the ketchup", "take the ketchup", "please grab the ketchup"} <= free  # what the exclusion removes
    kept = {normalize(o) for o in rephrasings(text, 200, exclude=["Grab the ketchup."])}
    assert not kept & {"grab the ketchup", "take the ketchup", "please grab the ketchup", "grab the ketchup please"}
    assert "i need you to grab the ketchup" in kept  # four words away


def test_no_training_rewrite_of_any_suite_is_an_evaluation_phrasing() -> None:
    excluded = evaluation_phrasings()
    held_out = {normalize(t) for name in list_suites() for task in get_suite(name).tasks()
                for t in get_suite(name).instructions(task)[1]}
    assert held_out <= {normalize(e) for e in excluded}
    rephraser = Rephraser(20, excluded)
    for name in list_suites():
        suite = get_suite(name)
        for task in suite.tasks():
            for text in suite.instructions(task)[0]:
                rewrites = {normalize(o) for o in rephraser.options(text)[1:]}
                assert rewrites and not rewrites & {normalize(e) for e in excluded}, (name, text)


def test_a_batch_draws_each_instruction_from_itself_and_its_rewrites() -> None:
    rephraser = Rephraser(3)
    texts = ["open the drawer"] * 200 + ["turn on the stove"]
    out = rephraser(texts, random.Random(0))
    assert set(out[:200]) == set(rephraser.options("open the drawer")) and len(rephraser.options("open the drawer")) == 4
    assert out[200] in rephraser.options("turn on the stove")
    assert out == rephraser(texts, random.Random(0))
    with pytest.raises(ValueError, match="per_instruction"):
        Rephraser(0)


def test_training_with_rephrase_feeds_rewrites_and_a_bad_count_is_refused(debug_overrides, monkeypatch):
    from dit_policy.config import ConfigError, load_config
    from dit_policy.training.loop import train
    from tests.conftest import REPO

    seen: list[list[str]] = []
    draw = Rephraser.__call__

    def record(self, texts, rng):
        out = draw(self, texts, rng)
        seen.append((list(texts), out))
        return out

    monkeypatch.setattr(Rephraser, "__call__", record)
    debug = REPO / "configs" / "debug.yaml"
    train(load_config(debug, [*debug_overrides, "train.threads=1", "name=rephrase", "train.steps=2",
                              "data.rephrase=4"]))
    given = {t for texts, _ in seen for t in texts}
    fed = {t for _, out in seen for t in out}
    assert len(seen) == 2 and fed - given  # rewrites reached the policy
    assert not {normalize(t) for t in fed} & {normalize(e) for e in evaluation_phrasings()}
    with pytest.raises(ConfigError, match="data.rephrase"):
        load_config(debug, [*debug_overrides, "data.rephrase=-1"])
