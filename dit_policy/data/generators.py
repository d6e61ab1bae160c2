"""Demo generators by source name (`data.generate.source`), contributed by installed packages.

The sources are `dit_policy.generators` entry points (data_tools declares metaworld, ogbench and libero in
pyproject.toml), so the training job generates its data when absent without dit_policy importing data_tools.
A generator is a module with `from_config(root, gen: GenerateConfig) -> manifest` (see data_tools/generate.py).
"""

from __future__ import annotations

from dit_policy.registry import Registry

GENERATORS = Registry("demo generator", entry_points="dit_policy.generators")
