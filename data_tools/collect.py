"""What every demo generator shares: the record-until-success loop and the `dit-data generate` tail.

`collect_until` runs attempts 0, 1, 2, ... of each key (a task, or None for one stream of episodes) in rounds
until each key has `needed` kept rollouts: each round attempts, for every key still short, the missing count
divided by the key's keep rate so far plus a 5% margin, in chunks of `chunk` attempts (one work item each, on
the worker pool or in this process). A rollout depends only on its (key, index), so `first_kept` — the first
`needed` kept rollouts in index order, and every attempt up to the last of them — is the same for any margin,
chunk size or worker count. `provenance` and `run_cli` are the generators' common provenance fields and
their CLI tail (generate, one line on a GenerationError, one summary line).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Hashable, Iterable, Sequence
from datetime import datetime, timezone
from typing import Any, TypeVar

import dit_policy
from dit_policy.errors import GenerationError

R = TypeVar("R")
K = TypeVar("K", bound=Hashable)


def collect_until(keys: Sequence[K], needed: int, cap: int, chunk: int, chunk_work: Callable[[K, int, int], Any],
                  run_chunk: Callable[[Any], list[R]], index: Callable[[R], tuple[K, int]],
                  is_kept: Callable[[R], bool], shortfall: Callable[[K, int, int], str], pool: Any = None,
                  bar: Any = None, tally: tuple[str, Callable[[R], bool]] | None = None) -> dict[K, list[R]]:
    """Every attempted rollout of each key, in index order, once each key has `needed` kept ones.

    Args:
        keys: what is collected separately (tasks; [None] for one stream).
        needed: kept rollouts wanted per key.
        cap: attempts allowed per key; a key still short then raises GenerationError(shortfall(key, kept,
            attempts)).
        chunk: attempts per work item.
        chunk_work: (key, start, stop) -> the work item of attempts [start, stop) that `run_chunk` takes.
        run_chunk: work item -> its rollouts (a module-level function when `pool` is given).
        index: rollout -> (key, attempt index).
        is_kept: whether a rollout is kept (succeeded).
        pool: a `data_tools.shards.worker_pool` (None: run in this process).
        bar: a tqdm bar whose total grows by each round's attempts and which advances per rollout.
        tally: (name, predicate): the bar's postfix shows `name=` the count of rollouts so far for which
            the predicate holds (e.g. the failures).
    """
    done: dict[K, dict[int, R]] = {k: {} for k in keys}
    next_index = dict.fromkeys(keys, 0)
    tallied = 0

    def kept(key: K) -> int:
        return sum(is_kept(r) for r in done[key].values())

    while short := [k for k in keys if kept(k) < needed]:
        work, attempts = [], 0
        for key in short:
            have, start = kept(key), next_index[key]
            if start >= cap:
                raise GenerationError(shortfall(key, have, start))
            rate = have / start if start else 1.0  # observed so far
            stop = min(cap, start + math.ceil(1.05 * (needed - have) / max(rate, 0.25)))
            work += [chunk_work(key, s, min(s + chunk, stop)) for s in range(start, stop, chunk)]
            attempts += stop - start
            next_index[key] = stop
        if bar is not None:
            bar.total += attempts
            bar.refresh()
        for rollouts in pool.imap_unordered(run_chunk, work) if pool is not None else map(run_chunk, work):
            for r in rollouts:
                key, i = index(r)
                done[key][i] = r
            if bar is not None:
                bar.update(len(rollouts))
            if tally is not None:
                tallied += sum(map(tally[1], rollouts))
                if bar is not None:
                    bar.set_postfix({tally[0]: tallied})
    return {k: [done[k][i] for i in sorted(done[k])] for k in keys}


def first_kept(ordered: Iterable[R], needed: int, is_kept: Callable[[R], bool]) -> tuple[list[R], list[R]]:
    """(the first `needed` kept rollouts, every rollout up to and including the last of them), index order."""
    ordered = list(ordered)
    keep_at = [i for i, r in enumerate(ordered) if is_kept(r)][:needed]
    last = keep_at[-1] if keep_at else -1
    return [ordered[i] for i in keep_at], ordered[: last + 1]


def provenance(generator: str, **fields: Any) -> dict[str, Any]:
    """The manifest provenance of a generator's dataset: its module, dit_policy's version, the generator's own
    `fields`, when it ran and the command line."""
    return {"generator": generator, "dit_policy_version": dit_policy.__version__, **fields,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"), "command": list(sys.argv)}


def run_cli(args: Any, generate: Callable[..., dict], summary: Callable[[dict], str], **options: Any) -> int:
    """`dit-data generate <source>`'s tail: `generate(args.out, **options)` with the output options every
    generator shares (`generate.add_output_options`), a GenerationError as one `dit-data: error:` line, then
    "wrote N episodes (F frames, <summary(provenance)>) in S shards to OUT in T s"."""
    start = time.perf_counter()
    try:
        manifest = generate(args.out, cameras=args.cameras, image_size=args.image_size, codec=args.codec,
                            overwrite=args.overwrite, progress=not args.no_progress, **options)
    except GenerationError as e:
        raise SystemExit(f"dit-data: error: {e}") from None
    print(f"wrote {manifest['num_episodes']} episodes ({manifest['num_frames']} frames, "
          f"{summary(manifest['provenance'])}) in {len(manifest['shards'])} shards to {args.out} "
          f"in {time.perf_counter() - start:.1f} s")
    return 0
