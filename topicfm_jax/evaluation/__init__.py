"""Matcher evaluation (eval.py).

- base: the interface of a benchmark kind (protocol, per-pair score, summary, table rows, curves,
  example caption) and the run options its scoring reads;
- homography, pose, correspondences: one module per kind; registry: {manifest kind: benchmark};
- metrics: the shared scores (error AUC, MMA, epipolar precision, success rates);
- runner: the CLI and the loop (input checks, resume, skipped pairs); report: summaries, tables,
  results.json, curves and example grids;
- methods: building the evaluated methods (TopicFM wrapper and loader); baselines: SIFT and ORB.
"""
