"""Episode stream: shards -> episodes -> windows -> normalized, shuffled, collated batches."""
