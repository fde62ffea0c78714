"""Tokenizers: text (byte-level BPE + special and action ids), action bins (OpenVLA), residual VQ.

    from ecot_jax.tokenize import TextTokenizer, BinTokenizer, VQTokenizer, normalize, unnormalize

`vq` is imported lazily so that `python -m ecot_jax.tokenize.vq` runs it exactly once.
"""

from ecot_jax.tokenize.bins import BinTokenizer, compute_action_stats, normalize, unnormalize
from ecot_jax.tokenize.text import TextTokenizer

__all__ = ["TextTokenizer", "BinTokenizer", "VQTokenizer", "compute_metrics", "compute_action_stats", "normalize",
           "unnormalize"]


def __getattr__(name):
    if name in ("VQTokenizer", "compute_metrics"):
        from ecot_jax.tokenize import vq

        return getattr(vq, name)
    raise AttributeError(f"module 'ecot_jax.tokenize' has no attribute {name!r}")
