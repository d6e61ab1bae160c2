"""torchrun worker of tests/models/test_moe.py: FSDP2 with DiTBlock as the wrap unit, on a noise-routed MoE policy.

Each rank trains 2 SGD steps on its own batch (so the ranks route to different experts); rank 0 checks the
sharded model against one unsharded copy that averages the ranks' gradients, and prints JSON.
"""

from __future__ import annotations

import copy
import json

import torch
import torch.distributed as dist
from torch.distributed.fsdp import fully_shard

from dit_policy.models.dit import DiTBlock
from tests.models.test_models import _batch, _perturb
from tests.models.test_moe import _moe_policy


def main() -> None:
    dist.init_process_group("gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    torch.set_num_threads(1)
    ref = _moe_policy(experts=4, top_k=1, every=1, router="noise")
    _perturb(ref)  # seeded: the same weights on every rank
    model = copy.deepcopy(ref)
    wrapped = [m for m in model.modules() if isinstance(m, DiTBlock)]
    for block in wrapped:
        fully_shard(block)
    fully_shard(model)
    opt, ref_opt = torch.optim.SGD(model.parameters(), lr=0.5), torch.optim.SGD(ref.parameters(), lr=0.5)
    used = []  # per step: experts each layer of this rank routed to
    for step in range(2):
        batches = [_batch(b=2, seed=10 * step + r) for r in range(world)]
        torch.manual_seed(1000 * step + rank)  # the diffusion noise of this rank's batch
        loss, metrics = model(batches[rank])
        loss.backward()
        opt.step()
        opt.zero_grad()
        used.append([(metrics[f"moe/block{i}/counts"] > 0).tolist() for i in range(len(wrapped))])
        for r in range(world):  # the reference: every rank's batch with its noise, gradients averaged
            torch.manual_seed(1000 * step + r)
            ref_loss, _ = ref(batches[r])
            (ref_loss / world).backward()
        ref_opt.step()
        ref_opt.zero_grad()
    diff = 0.0
    moved = 0.0
    start = _moe_policy(experts=4, top_k=1, every=1, router="noise")
    _perturb(start)
    start_sd = start.state_dict()
    for (name, p), (_, q) in zip(model.named_parameters(), ref.named_parameters()):
        full = p.full_tensor() if hasattr(p, "full_tensor") else p
        diff = max(diff, float((full.detach() - q.detach()).abs().max()))
        moved = max(moved, float((q.detach() - start_sd[name]).abs().max()))
    all_used = [None] * world
    dist.all_gather_object(all_used, used)
    if rank == 0:
        print(json.dumps({"max_abs_diff": diff, "max_update": moved, "wrapped_blocks": len(wrapped),
                          "sharded": sum(hasattr(p, "full_tensor") for p in model.parameters()),
                          "used": all_used}))
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
