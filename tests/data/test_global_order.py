"""data.order=global: one sample order for every world size and worker count, and resumes that continue it.

The parts are driven directly (part, parts), as ranks x DataLoader workers would be; key accounting is on the
windows' keys ("<episode>:<step>"), which are unique per window.
"""

from __future__ import annotations

import itertools
from collections import Counter

import pytest
import torch

from data_tools.shards import load_manifest
from dit_policy.data.global_order import global_part, part_batches
from dit_policy.data.mixture import build_stream, embodiments_and_normalizers
from tests.data.test_mixture import _dataset


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    root = tmp_path_factory.mktemp("global")
    roots = [_dataset(root, "arm_a", 10, 0), _dataset(root, "arm_b", 5, 1)]
    manifests = [load_manifest(r) for r in roots]
    specs, norms = embodiments_and_normalizers(manifests, "mean_std", "min_max")
    return roots, manifests, specs, norms


def _build(sources, order, n_sources=1, batch=6, buffer=20, resample=True, start_weight=1):
    roots, manifests, specs, norms = sources
    roots, manifests = roots[:n_sources], manifests[:n_sources]
    names = [s["name"] for s in specs][:n_sources]
    return build_stream(roots, manifests, [0.7, 0.3][:n_sources], "weights", norms, names, 2, 4, batch, buffer,
                        seed=3, resample=resample, order=order, start_weight=start_weight)


def _part(stream, part: int, parts: int, start: int = 0):
    srcs = getattr(stream, "sources", [stream])
    probs = getattr(stream, "probs", [1.0])

    def collate(windows, i0):
        from dit_policy.data.stream import collate_windows
        return collate_windows(windows, stream.embodiments, stream.state_dim, stream.action_dim)

    return part_batches(srcs, probs, stream.seed, stream.batch_size, start, part, parts, collate)


def _interleaved(stream, parts: int, n: int, start: int = 0) -> list[list[str]]:
    """The first n global batches as P parts produce them, global batch j from part j % P."""
    its = [_part(stream, p, parts, start) for p in range(parts)]
    return [next(its[j % parts])["key"] for j in range(n)]


@pytest.mark.parametrize("n_sources,start_weight", [(1, 1), (2, 1), (1, 3)])
def test_one_process_global_order_is_the_part_order(sources, n_sources, start_weight):
    """With one process and no workers, global order changes nothing: the same batches, tensor for tensor
    (also with segment starts weighted: data.segment_start_weight)."""
    part = iter(_build(sources, "part", n_sources, start_weight=start_weight))
    glob = iter(_build(sources, "global", n_sources, start_weight=start_weight))
    for _ in range(40):  # 240 windows: several epochs of the 10 + 5 short episodes
        a, b = next(part), next(glob)
        assert a["key"] == b["key"]
        # exact: the same windows through the same ops
        torch.testing.assert_close(b["obs"]["state"], a["obs"]["state"], rtol=0, atol=0)
        torch.testing.assert_close(b["action"], a["action"], rtol=0, atol=0)


@pytest.mark.parametrize("n_sources", [1, 2])
def test_global_order_does_not_depend_on_the_number_of_parts(sources, n_sources):
    stream = _build(sources, "global", n_sources)
    one = _interleaved(stream, 1, 30)
    assert len(set(map(tuple, one))) == 30  # the batches differ (a test that could not fail otherwise)
    for parts in (2, 3, 4):
        assert _interleaved(stream, parts, 30) == one, parts


def test_parts_follow_ranks_and_workers():
    # rank r's k-th loader batch comes from worker k % workers: global batch k * world + r
    world, workers = 2, 3
    for k, r in itertools.product(range(12), range(world)):
        part, parts = global_part((r, world), (k % workers, workers))
        assert parts == 6 and (k * world + r) % parts == part


@pytest.mark.parametrize("before,after", [(2, 1), (1, 2), (2, 3)])
def test_resume_at_another_world_size_sees_exactly_the_uninterrupted_samples(sources, before, after):
    """Key accounting over one epoch (no resampling): P parts for k steps, then P' parts from the saved sample
    position, together see every window of the epoch once, in the uninterrupted run's order."""
    stream = _build(sources, "global", 1, resample=False)
    total = sum(e.windows for shard in stream.index for e in shard)
    uninterrupted = [k for b in _part(stream, 0, 1) for k in b["key"]]
    assert len(uninterrupted) == total and len(set(uninterrupted)) == total  # each window once
    steps = 3
    cut = _interleaved(stream, before, steps * before)
    consumed = sum(len(b) for b in cut)  # what the checkpoint records: samples = step * world * batch
    its = [_part(stream, p, after, start=consumed) for p in range(after)]
    rest, j = [], 0
    while True:
        try:
            rest.append(next(its[j % after])["key"])
        except StopIteration:
            break
        j += 1
    seen = [k for b in cut + rest for k in b]
    assert seen == uninterrupted
    assert not [k for k, c in Counter(seen).items() if c > 1] and set(seen) == set(uninterrupted)


def test_global_order_skips_a_corrupt_episode_on_every_part_alike(sources, tmp_path):
    """A truncated shard is left out of the index, counted once, and the parts still agree."""
    import shutil

    from data_tools.shards import load_manifest as lm
    from dit_policy.data.stream import shard_urls

    root = tmp_path / "arm_a"
    shutil.copytree(sources[0][0], root)
    manifest = lm(root)
    first = shard_urls(root, manifest)[0]
    data = open(first, "rb").read()
    open(first, "wb").write(data[: len(data) // 2])
    roots, _, specs, norms = sources
    stream = build_stream([str(root)], [manifest], [1.0], "weights", norms, ["arm_a"], 2, 4, 6, 20, seed=3,
                          resample=False, order="global")
    assert stream.corrupt == 1 and stream.index[0] == []
    keys = [k for b in _part(stream, 0, 1) for k in b["key"]]
    assert keys and not any(k.startswith(f"arm_a__{i:03d}") for i in range(4) for k in keys)  # shard 0 gone
    assert _interleaved(stream, 2, 4) == _interleaved(stream, 1, 4)


def test_dataloader_workers_keep_the_global_order(sources):
    """Real DataLoader workers (round-robin) give the same batches as no workers, and a resume from a sample
    position with another worker count continues the same sequence."""
    from dit_policy.data.stream import make_loader

    def keys(workers: int, n: int, start: int = 0) -> list[list[str]]:
        stream = _build(sources, "global", 2)
        stream.start_sample = start
        it = iter(make_loader(stream, workers, seed=0))
        return [next(it)["key"] for _ in range(n)]

    plain = keys(0, 12)
    assert keys(2, 12) == plain
    assert keys(3, 6, start=6 * 6) == plain[6:]  # batch_size 6: six batches consumed
