"""Data: scan simulator, benchmark loaders, the Decision PCR dataset (builder and shard format)."""
