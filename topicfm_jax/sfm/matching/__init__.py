"""Step 1, matching many pairs: each image through the backbone once (`pair_matching.match_pairs`, a bounded
feature cache), the pair stage per pair, every pair written as it finishes to the resumable raw-match store
(`store`: one file per shard, `merge_shards`)."""
