"""The VLA model: ViT or pretrained DINOv2 / SigLIP towers + projector + Qwen2-style decoder LM,
KV-cache decoding (plain and speculative), HF weight import (LM: weights.py; towers and Prismatic VLMs: tower_weights.py).

    from ecot_jax.model import VLA, init_params, token_loss, Decoder
"""

from ecot_jax.model.decode import Decoded, Decoder
from ecot_jax.model.layers import validate_model_config
from ecot_jax.model.speculative import SpeculativeDecoder
from ecot_jax.model.vla import (
    VLA, abstract_params, count_params, init_params, model_flops_per_token, param_breakdown,
    preset_model_config, token_loss)

__all__ = ["VLA", "Decoder", "Decoded", "SpeculativeDecoder", "init_params", "abstract_params", "count_params", "param_breakdown",
           "model_flops_per_token", "preset_model_config", "token_loss", "validate_model_config"]
