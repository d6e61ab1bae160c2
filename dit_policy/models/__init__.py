"""Models: the DiT denoiser trunk, encoders, and the one Policy class."""
