"""`topicfm-jax` command line."""

from topicfm_jax.cli.main import main

__all__ = ["main"]
