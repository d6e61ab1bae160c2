"""Training-time rephrasings of instructions (`data.rephrase`): each training window's instruction is replaced
by one drawn uniformly from itself and up to N rewrites of it, so the policy sees several phrasings of every
task instead of the one or three its demos were written with.

The rewrites come from a fixed table of interchangeable words of manipulation instructions (`SWAPS`: verbs,
prepositions, nouns such as goal/target) and sentence frames (`FRAMES`: "please ...", "can you ...?"), written
for this module without reference to any suite's evaluation phrasings. Every phrasing an evaluation uses
(`dit_policy.eval.suites.evaluation_phrasings`: the held-out paraphrases of every suite and LIBERO-PRO's own
instructions) is then removed, and so is every rewrite one word away from one (a word changed, added or
dropped), so train and evaluation phrasings stay disjoint, not just different by a word (tested).

Rewrites are deterministic: `rephrasings(text, n)` enumerates the table's combinations in a fixed order and
shuffles them with a seed from the text's CRC-32, the same on every machine and run.
"""

from __future__ import annotations

import itertools
import random
import re
import zlib
from collections.abc import Iterable

__all__ = ["FRAMES", "Rephraser", "SWAPS", "normalize", "rephrasings"]

# groups of interchangeable phrases (whole words); a phrase in the text may become any other of its group
SWAPS: tuple[tuple[str, ...], ...] = (
    ("pick up", "grab", "take", "lift", "get"),
    ("place", "put", "set"),
    ("it in the", "it into the", "it inside the"),
    ("it on the", "it onto the", "it on top of the"),
    ("open", "pull open"),
    ("close", "shut"),
    ("turn on", "switch on"),
    ("turn off", "switch off"),
    ("goal", "target"),
    ("gripper", "hand"),
    ("move", "bring"),
)
FRAMES: tuple[str, ...] = ("{}", "please {}", "{} please", "now {}", "can you {}?", "robot, {}", "i need you to {}")
MAX_COMBINATIONS = 4096  # enumerated per instruction before the shuffle


def normalize(text: str) -> str:
    """Lower case, single spaces, no trailing punctuation: the form phrasings are compared in."""
    return " ".join(text.lower().split()).rstrip(".!?")


def _near(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    """Whether word sequences `a` and `b` are at most one word apart (word-level edit distance <= 1)."""
    if abs(len(a) - len(b)) > 1:
        return False
    if len(a) == len(b):
        return sum(x != y for x, y in zip(a, b)) <= 1
    short, long = (a, b) if len(a) < len(b) else (b, a)
    i = next((k for k, (x, y) in enumerate(zip(short, long)) if x != y), len(short))
    return short[i:] == long[i + 1:]


def _slots(text: str) -> tuple[list[str], list[tuple[str, ...]]]:
    """Split `text` around its swappable phrases: (literal pieces, the group of each phrase between them)."""
    pattern = "|".join(sorted((re.escape(p) for g in SWAPS for p in g), key=len, reverse=True))
    pieces, groups, last = [], [], 0
    for m in re.finditer(rf"\b(?:{pattern})\b", text):
        pieces.append(text[last:m.start()])
        groups.append(next(g for g in SWAPS if m.group(0) in g))
        last = m.end()
    pieces.append(text[last:])
    return pieces, groups


def rephrasings(text: str, n: int, exclude: Iterable[str] = ()) -> list[str]:
    """Up to `n` rewrites of `text`: never `text` itself, nor a phrasing of `exclude` or one word away from one
    (compared `normalize`d)."""
    base = normalize(text)
    near = [tuple(normalize(e).split()) for e in exclude]
    pieces, groups = _slots(base)
    out, seen = [], set()
    choices = itertools.islice(itertools.product(*groups, FRAMES), MAX_COMBINATIONS)
    combos = list(choices)
    random.Random(zlib.crc32(base.encode())).shuffle(combos)
    for *words, frame in combos:
        body = "".join(p + w for p, w in zip(pieces, words)) + pieces[-1]
        candidate = frame.format(body)
        key = normalize(candidate)
        if key == base or key in seen or any(_near(tuple(key.split()), e) for e in near):
            continue
        seen.add(key)
        out.append(candidate)
        if len(out) == n:
            break
    return out


class Rephraser:
    """Draws each instruction of a batch from itself and its `per_instruction` rewrites (cached per text).

    Args:
        per_instruction: rewrites per instruction (>= 1).
        exclude: phrasings never produced (every evaluation phrasing).
    """

    def __init__(self, per_instruction: int, exclude: Iterable[str] = ()) -> None:
        if per_instruction < 1:
            raise ValueError(f"per_instruction must be >= 1, got {per_instruction}")
        self.per_instruction = per_instruction
        self.exclude = frozenset(normalize(e) for e in exclude)
        self._options: dict[str, list[str]] = {}

    def options(self, text: str) -> list[str]:
        """`text` and its rewrites."""
        if text not in self._options:
            self._options[text] = [text, *rephrasings(text, self.per_instruction, self.exclude)] if text else [text]
        return self._options[text]

    def __call__(self, texts: list[str], rng: random.Random) -> list[str]:
        return [rng.choice(self.options(t)) for t in texts]
