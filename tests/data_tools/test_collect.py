"""The generators' shared record-until-success loop (data_tools.collect): the kept rollouts and the attempts
reported depend only on each rollout's (key, index), never on the chunking or the margin; a key that stays
short is named."""

from __future__ import annotations

import pytest

from data_tools.collect import collect_until, first_kept
from dit_policy.errors import GenerationError


def _rollouts(work: tuple) -> list[tuple[str, int, bool]]:
    """Attempt i of key "a" fails when i % 3 == 1; key "b" succeeds only at even attempts above 3."""
    key, start, stop = work
    return [(key, i, i % 3 != 1 if key == "a" else (i > 3 and i % 2 == 0)) for i in range(start, stop)]


def _collect(keys, needed, cap, chunk, **kw):
    return collect_until(keys, needed, cap, chunk, lambda k, s, e: (k, s, e), _rollouts, lambda r: (r[0], r[1]),
                         lambda r: r[2], lambda k, have, tried: f"{k}: {have} of {tried}", **kw)


@pytest.mark.parametrize("chunk", [1, 4, 100])
def test_the_first_successes_whatever_the_chunking(chunk: int) -> None:
    done = _collect(["a", "b"], 5, 60, chunk)
    kept, tried = first_kept(done["a"], 5, lambda r: r[2])
    assert [r[1] for r in kept] == [0, 2, 3, 5, 6] and [r[1] for r in tried] == list(range(7))
    kept, tried = first_kept(done["b"], 5, lambda r: r[2])
    assert [r[1] for r in kept] == [4, 6, 8, 10, 12] and len(tried) == 13
    assert [r[1] for r in done["b"]] == list(range(len(done["b"])))  # every attempt once, in index order


def test_a_short_key_is_named_and_the_bar_counts_attempts() -> None:
    class Bar:
        total, n, postfix = 0, 0, None

        def refresh(self) -> None:
            pass

        def update(self, k: int) -> None:
            self.n += k

        def set_postfix(self, values: dict) -> None:
            self.postfix = values

    bar, seen = Bar(), []
    with pytest.raises(GenerationError, match=r"^b: 2 of 8$"):
        _collect(["a", "b"], 3, 8, 2, bar=bar, tally=("failed", lambda r: seen.append(r) or not r[2]))
    assert bar.n == bar.total == len(seen) > 0
    assert bar.postfix == {"failed": sum(not r[2] for r in seen)} and bar.postfix["failed"] > 0
    done = _collect(["a"], 2, 8, 2)
    assert first_kept(done["a"], 2, lambda r: r[2])[0][-1][1] == 2
    assert first_kept([], 2, lambda r: r) == ([], [])
