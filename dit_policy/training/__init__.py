"""The one training loop (Accelerate), checkpointing and logging."""
