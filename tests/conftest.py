"""Shared fixtures: a tiny MetaWorld dataset generated once per test session, offline and fast."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
torch.set_num_threads(2)

REPO = Path(__file__).resolve().parents[1]
DEBUG_TASKS = ["reach-v3", "drawer-close-v3"]


@pytest.fixture(scope="session")
def debug_data(tmp_path_factory) -> Path:
    """2 tasks x 3 expert episodes of MetaWorld, as shards + manifest (what configs/debug.yaml generates)."""
    from data_tools.metaworld_gen import generate_metaworld

    root = tmp_path_factory.mktemp("data") / "debug"
    generate_metaworld(root, suite="mt10", episodes_per_task=3, workers=1, seed=0, tasks=DEBUG_TASKS,
                       episodes_per_shard=2, progress=False)
    return root


@pytest.fixture
def debug_overrides(debug_data, tmp_path) -> list[str]:
    """Overrides that point configs/debug.yaml at the session dataset and a per-test run root."""
    return [f"data.root={debug_data}", f"run_root={tmp_path / 'runs'}", "data.generate.enabled=false"]


@pytest.fixture(scope="module")
def one_thread():
    """Tiny models gain nothing from intra-op threads, and spin-waiting threads crawl on a busy machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def busy_core():
    """A process that keeps one core busy for the test's length: CI machines are loaded, and timing races
    (a signal that lands on another line, a pipe that breaks before the process is reaped) show up there."""
    import subprocess
    import sys

    # it spins until its parent is gone, so a killed pytest does not leave it eating a core
    spin = "import os\nparent = os.getppid()\nwhile os.getppid() == parent:\n    pass\n"
    proc = subprocess.Popen([sys.executable, "-c", spin])
    try:
        yield proc
    finally:
        proc.kill()
        proc.wait()
