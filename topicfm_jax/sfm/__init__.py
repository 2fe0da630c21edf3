"""Structure from motion and visual localization on TopicFM matches (the paper's third application).

The pipeline, one module a stage:
- `pairs`: which pairs to match (exhaustive, sequential, an hloc pairs file), shards, a cache-friendly order;
- `matching`: every image through the backbone once (a bounded feature cache), the pair stage per pair,
  results written as they finish (`store`: resumable, one file per shard, `merge_shards`);
- `keypoints`: one keypoint set per image, merging the matches' keypoints closer than a radius
  (Patch2Pix / the paper: 2 px), and index matches per pair;
- `hloc_files`: hloc's `features.h5` / `matches.h5` layout;
- `colmap`: a COLMAP database (pycolmap), incremental mapping, triangulation from known poses, model stats;
- `localize`: queries against a model: 2D-3D matches through the model's keypoints, absolute pose;
- `protocols`: the paper's localization settings (Aachen, InLoc) by name;
- `reconstruct`: the `topicfm-jax reconstruct` pipeline.

pycolmap is an optional dependency (`pip install 'topicfm-jax[sfm]'`), imported where it is used.
"""
