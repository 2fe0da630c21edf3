"""Evaluate TopicFM beside SIFT and ORB on the dev set (`python eval.py --help`).

The entry point only: the run is `topicfm_jax.evaluation.runner`, one module per benchmark kind
(`evaluation.homography`, `.pose`, `.correspondences`), outputs in `evaluation.report`.
"""

from topicfm_jax.evaluation.runner import main

if __name__ == "__main__":
    main()
