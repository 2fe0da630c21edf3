"""Retrieval for unordered photo collections: which pairs to match when matching every pair is too much.
Each image gets a global descriptor from TopicFM's own backbone features (`descriptors`: pooled coarse
features and a histogram of TopicFM's topics), made in the backbone pass the matching uses anyway and kept in
hloc's global-feats.h5 layout; each image is paired with its K most similar (`ranking`: chunked products)."""
