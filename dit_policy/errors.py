"""Failures the command lines report as one line, with no traceback (DIT_POLICY_DEBUG=1 shows it).

`ReportedError` is the base of every known failure that is not a bad value (those are ValueErrors:
ConfigError, CheckpointError, ConvertError): a run that cannot go on, an expert that fails too often, an env
worker that died, a renderer that cannot open. Its message names what broke and, where it can, what to do.
`dit-train`, `dit-eval` and `dit-data` print it (and an OSError: a full disk, a missing permission) as
`error: <message>` and exit non-zero.
"""

from __future__ import annotations


class ReportedError(RuntimeError):
    """A known failure, reported as one line naming what broke."""


class GenerationError(ReportedError):
    """A scripted expert (or oracle) failed too often to yield the requested number of successful episodes."""


class CorruptDataError(ReportedError):
    """More of a dataset's records are corrupt than `data.max_corrupt_fraction` allows."""


class RenderError(ReportedError):
    """Offscreen rendering could not start (no EGL / OSMesa)."""


def one_line(err: BaseException) -> str:
    """`err`'s message on one line (an OSError keeps its errno text and file name; an error a DataLoader
    worker raised, which torch re-raises with the worker's traceback in its message, keeps its own message)."""
    text = str(err)
    if "Original Traceback" in text:
        last = text.strip().splitlines()[-1]  # "module.ErrorType: message"
        text = last.split(": ", 1)[1] if ": " in last else last
    return " ".join(text.split()) or type(err).__name__
