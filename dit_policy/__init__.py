"""dit-policy: multi-task, language-conditioned diffusion-transformer robot policies."""

__version__ = "0.1.0"
