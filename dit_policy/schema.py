"""What every component's config dataclass shares (a leaf module: it imports nothing of dit_policy).

Each component keeps its schema beside itself (`DiTConfig` in models/dit.py, `MoEConfig` in models/moe.py,
`VisionConfig` in models/vision.py, `FlowConfig` in diffusion.py, ...) and validates it in `__post_init__`
with `check`; dit_policy/config.py only composes them.
"""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration problem, reported as one line naming the key."""


def check(ok: bool, key: str, msg: str) -> None:
    """Raise ConfigError("config key '<key>': <msg>") unless `ok`."""
    if not ok:
        raise ConfigError(f"config key '{key}': {msg}")
