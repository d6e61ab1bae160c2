"""training/workers.py: a DataLoader worker's death is one WorkerDied naming the step, wherever it surfaces."""

from __future__ import annotations

import os
import signal
import time

import pytest
import torch
from torch.utils.data import DataLoader, IterableDataset

from dit_policy.training.errors import TrainingError
from dit_policy.training.workers import DEATH_MARK, WorkerDied, guard


class _Endless(IterableDataset):
    def __iter__(self):
        while True:
            yield torch.zeros(2)


def _loader():
    return iter(DataLoader(_Endless(), batch_size=4, num_workers=1))


def test_death_inside_the_step_code_is_one_line():
    """The worker dies while the main thread is busy elsewhere (not in next()): torch's SIGCHLD handler raises
    there, and guard still names the step."""
    batches = _loader()
    next(batches)
    handler = signal.getsignal(signal.SIGCHLD)
    step = 7
    with pytest.raises(WorkerDied, match=r"a DataLoader worker died at step 7 \(pid \[\d+\]"):
        with guard(batches, lambda: step):
            os.kill(batches._workers[0].pid, signal.SIGKILL)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:  # the step's own work, until the handler interrupts it
                torch.ones(64, 64) @ torch.ones(64, 64)
            pytest.fail("torch's SIGCHLD handler never fired")
    assert signal.getsignal(signal.SIGCHLD) is handler  # torch's watch is back for later loaders
    assert not batches._workers[0].is_alive()


def test_death_while_drawing_batches_is_one_line():
    """The worker dies while the loop draws batches: next() or torch's handler, whichever sees it first (a
    race: both must end the same way, and nothing outside the guard may wait on the dead worker)."""
    batches = _loader()
    next(batches)
    with pytest.raises(WorkerDied, match="died at step 3"):
        with guard(batches, lambda: 3):
            os.kill(batches._workers[0].pid, signal.SIGKILL)
            for _ in range(100_000):  # buffered batches first, then the loader notices
                next(batches)


class _Worker:
    """Stands in for a worker process: the first look at its exit code is where torch's handler fires."""

    def __init__(self, fire: int, code: int | None = -9):
        self.pid, self.fire, self.code = 4242, fire, code

    @property
    def exitcode(self):
        if self.fire:
            self.fire -= 1
            raise RuntimeError(f"{DEATH_MARK} 4242) is killed by signal: Killed. ")
        return self.code


class _Batches:
    def __init__(self, fire: int, code: int | None = -9):
        self._workers = [_Worker(fire, code)]
        self.shut = 0

    def _shutdown_workers(self):
        self.shut += 1


@pytest.mark.parametrize("fire", [1, 2])
def test_handler_firing_inside_the_diagnosis_still_gives_one_line(fire):
    batches = _Batches(fire)
    with pytest.raises(WorkerDied, match=r"died at step 5 \(pid \[4242\]"):
        with guard(batches, lambda: 5):
            raise EOFError()  # the worker's pipe broke
    assert batches.shut == 1


def test_other_errors_pass_through_untouched():
    batches = _Batches(0, code=None)  # the worker is alive
    with pytest.raises(RuntimeError, match="mat1 and mat2"):
        with guard(batches, lambda: 1):
            raise RuntimeError("mat1 and mat2 shapes cannot be multiplied")
    with pytest.raises(RuntimeError, match="Caught ValueError in DataLoader worker process 0"):  # it raised, not died
        with guard(batches, lambda: 1):
            raise RuntimeError("Caught ValueError in DataLoader worker process 0.")
    with pytest.raises(TrainingError, match="non-finite loss"):
        with guard(_Batches(1), lambda: 1, keep=(TrainingError,)):
            raise TrainingError("non-finite loss (nan)")
    assert batches.shut == 0
