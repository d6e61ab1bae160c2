"""Tools that turn demonstrations into WebDataset episode shards with a manifest."""
