"""Launched by tests/training/test_faults.py (also under `accelerate launch`; a helper script, not a test module).

    python -m tests.keys_probe --config C [key=value ...]
        the real `train.py` entry; every rank records the window keys of each batch it trained on and writes
        <run_dir>/keys/rank<r>_from<start step>.json = {"world_size", "steps": {step: [keys]}}.
"""

from __future__ import annotations

import json
import sys

import dit_policy.training.cli as cli
import dit_policy.training.loop as loop
from dit_policy.config import load_config


def main(argv: list[str]) -> int:
    seen: dict = {"keys": []}
    update = loop.update_policy

    def recording(policy, batch, optimizer, scheduler, accelerator, grad_clip):
        seen["accelerator"] = accelerator
        seen["keys"].append(list(batch["key"]))
        return update(policy, batch, optimizer, scheduler, accelerator, grad_clip)

    loop.update_policy = recording  # train() looks it up in its module at call time
    rc = cli.main(argv)
    if rc:
        return rc
    config = argv[argv.index("--config") + 1]
    cfg = load_config(config, [a for a in argv if "=" in a and not a.startswith("--")])
    acc = seen["accelerator"]
    summary = json.loads((cfg.run_dir / "summary.json").read_text())
    start = summary["start_step"]
    out = cfg.run_dir / "keys"
    out.mkdir(parents=True, exist_ok=True)
    steps = {start + i: k for i, k in enumerate(seen["keys"])}  # grad_accum = 1
    (out / f"rank{acc.process_index}_from{start}.json").write_text(
        json.dumps({"world_size": acc.num_processes, "steps": steps}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
