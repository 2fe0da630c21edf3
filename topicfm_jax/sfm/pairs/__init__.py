"""Which pairs to match: pair lists (exhaustive, sequential, an hloc pairs file; `lists`), the order that
reuses the feature cache (`order`), and the share of the pairs one process of many takes (`shards`)."""
