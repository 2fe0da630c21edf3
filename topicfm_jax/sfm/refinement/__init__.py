"""Step 3 (optional), track refinement: the observations of each track moved to agree in a dense feature map
(`keypoint_adjustment`, with `dense_maps` and the numerical core `featuremetric`), and after mapping the
model's tracks adjusted again and bundle-adjusted (`model_adjustment`)."""
