"""A DataLoader worker that dies becomes one TrainingError, however its death surfaces.

A worker killed from outside (the OOM killer on a loaded node, kill -9) reaches the main process in one of
two ways:
- the loader's `next()` raises: RuntimeError, ConnectionError or EOFError, depending on what the worker was
  doing when it died (its pipe may break before the process is reaped);
- torch's SIGCHLD handler, which the loader installs, raises RuntimeError("DataLoader worker (pid N) is
  killed by signal: Killed.") on whatever line the main thread is running: the forward pass, a checkpoint
  write, or the diagnosis of the first error itself.

`guard(batches, step_of)` wraps the whole training loop and catches both. While it diagnoses, it swaps
torch's handler for a no-op (so nothing can raise from inside it), shuts the loader down (its workers
joined, their pids unregistered from torch's watch) and only then puts the handler back.
"""

from __future__ import annotations

import contextlib
import signal
import time
from collections.abc import Callable, Iterator

from dit_policy.training.errors import TrainingError

# torch's words for a worker that died (its SIGCHLD handler, and the loader's timeout check). A worker that
# raised is a different message ("Caught ValueError in DataLoader worker process 0") and a different problem.
DEATH_MARK = "DataLoader worker (pid"
REAP_WAIT_S = 5.0  # a killed worker's broken pipe can be seen before the kernel lets us reap the process


class WorkerDied(TrainingError):
    """A DataLoader worker process died (its message is the one line the user sees)."""


def kill_first_worker(batches) -> None:
    """SIGKILL the loader's first worker (the `kill_worker` fault of training/faults.py)."""
    workers = getattr(batches, "_workers", [])
    if workers:
        import os

        os.kill(workers[0].pid, signal.SIGKILL)


def _quiet(*_args) -> None:
    """Stands in for torch's SIGCHLD handler while a death is being diagnosed: a further worker's exit
    (the loader's own shutdown, say) must not raise into the diagnosis."""


def _disarm() -> object:
    """Install the no-op SIGCHLD handler; returns the one it replaced. Retries when torch's handler fires on
    the way in (one SIGCHLD per dead child, so this ends)."""
    while True:
        try:
            return signal.signal(signal.SIGCHLD, _quiet)
        except RuntimeError as err:  # the handler ran between two bytecodes of this very call
            if DEATH_MARK not in str(err):
                raise


def _dead_pids(workers: list, wait_s: float) -> list[int]:
    """Pids of workers that have exited, polling up to `wait_s` seconds for the first one (no join: a live
    worker must not hold the diagnosis)."""
    deadline = time.monotonic() + wait_s
    while True:
        dead = [w.pid for w in workers if w.exitcode is not None]
        if dead or time.monotonic() >= deadline:
            return dead
        time.sleep(0.05)


def _shutdown(batches) -> None:
    """Stop the loader's remaining workers now (what the iterator's __del__ would do later, at an
    unknown line, with torch's handler possibly armed)."""
    stop = getattr(batches, "_shutdown_workers", None)
    if stop is not None:
        with contextlib.suppress(Exception):
            stop()


def diagnose(err: BaseException, batches, step: int) -> WorkerDied | None:
    """The WorkerDied that `err` stands for, or None when no worker died (a real error to re-raise)."""
    names_death = DEATH_MARK in str(err)
    if not names_death and not isinstance(err, (RuntimeError, ConnectionError, EOFError)):
        return None
    workers = list(getattr(batches, "_workers", []))
    if not workers and not names_death:
        return None
    previous = _disarm()
    try:
        # a broken pipe may come before the worker can be reaped: wait for it; any other error only looks
        wait = REAP_WAIT_S if isinstance(err, (ConnectionError, EOFError)) else 0.0
        dead = _dead_pids(workers, 0.0 if names_death else wait)
        if not dead and not names_death:
            return None
        _shutdown(batches)
    finally:
        signal.signal(signal.SIGCHLD, previous)
    first = str(err).splitlines()[0] if str(err) else type(err).__name__
    return WorkerDied(f"a DataLoader worker died at step {step} (pid {dead or '?'}: {first}); "
                      "resume=true continues from the last checkpoint")


@contextlib.contextmanager
def guard(batches, step_of: Callable[[], int], keep: tuple[type[BaseException], ...] = ()) -> Iterator[None]:
    """Around the loop that draws from `batches`: a worker's death, wherever it surfaces, leaves as one
    WorkerDied naming the step `step_of()` returns; errors of the `keep` types pass through untouched."""
    try:
        yield
    except keep:
        raise
    except Exception as err:  # noqa: BLE001 - re-raised unless it is a worker's death
        while True:  # torch's handler may fire again while we look (one more dead child): look again
            try:
                died = diagnose(err, batches, step_of())
                break
            except RuntimeError as again:
                if DEATH_MARK not in str(again):
                    raise
                err = again
        if died is None:
            raise
        raise died from None
