"""The training side's one error type: a run that cannot go on, reported by the CLIs as one line."""

from dit_policy.errors import ReportedError


class TrainingError(ReportedError):
    """A run that cannot go on (non-finite loss, refused overwrite, a dead DataLoader worker)."""
