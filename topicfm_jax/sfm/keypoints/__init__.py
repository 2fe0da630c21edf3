"""Step 2, keypoints across pairs: one keypoint set per image from all its pairs' matches (`merge`, in memory;
`stream`, image by image from the store), index matches per pair, and the tracks they make (`tracks`)."""
