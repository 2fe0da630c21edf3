"""One-off studies: each answers one question for the docs (its header says which, what it found, when, and
the section it feeds). Run them as modules from the checkout: `python -m studies.refine_loso ...`. The maintained
benchmarks are in `benchmarks/`."""
