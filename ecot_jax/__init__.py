"""ecot_jax: embodied chain-of-thought VLA training (ECoT-Lite recipes) and batched MJX evaluation in JAX."""

__version__ = "0.1.0"
