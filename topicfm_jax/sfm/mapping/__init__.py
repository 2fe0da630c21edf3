"""Step 4, mapping: a COLMAP database of the keypoints and matches, two-view verification, incremental mapping
or triangulation from known poses (`colmap`, `build.build_model`), large reference models triangulated in
blocks (`blocks`)."""
