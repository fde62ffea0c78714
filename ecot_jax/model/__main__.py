"""`python -m ecot_jax.model --presets`: parameter counts of every model preset.

`python -m ecot_jax.model --tower-states HF_DIR --pixels P.npy --out S.npy`: the hidden states of a
local transformers DINOv2 (with registers) or SigLIP vision checkpoint as our JAX tower computes
them, to compare an import with any reference. P.npy holds pixels as transformers takes them
(NCHW float, already normalised); S.npy receives [depth + 1, B, T, D]: the embeddings, then every
block's output, prefix tokens included, in transformers' order (`output_hidden_states=True`).
"""

from __future__ import annotations

import argparse
import sys
from typing import Optional

from ecot_jax.cli import main_wrapper
from ecot_jax.config import MODEL_PRESETS, PRESETS
from ecot_jax.errors import UserError
from ecot_jax.model.vision import num_patches
from ecot_jax.model.vla import model_flops_per_token, param_breakdown, preset_model_config


@main_wrapper
def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ecot_jax.model", description=__doc__, allow_abbrev=False)
    p.add_argument("--presets", action="store_true", help="print each preset's parameter count")
    p.add_argument("--vocab", type=int, default=0,
                   help="vocabulary size (default: the preset's text_vocab + 5 specials + 256 action codes)")
    p.add_argument("--image-size", type=int, default=0, help="image size (default: the preset's)")
    p.add_argument("--tower-states", metavar="HF_DIR", default=None,
                   help="a local transformers DINOv2 / SigLIP checkpoint: write its hidden states (with --pixels, --out)")
    p.add_argument("--pixels", default=None, help="--tower-states: .npy of NCHW pixels, already normalised")
    p.add_argument("--out", default=None, help="--tower-states: .npy to write, [depth+1, B, T, D]")
    args = p.parse_args(argv)
    if args.tower_states:
        return _tower_states(args)
    if not args.presets:
        raise UserError("nothing to do; pass --presets or --tower-states HF_DIR")
    for flag, v in (("--vocab", args.vocab), ("--image-size", args.image_size)):
        if v < 0:
            raise UserError(f"{flag} must be positive (or 0 for the preset's), got {v}")
    if args.image_size:
        bad = [f"{n} (patch {preset_model_config(n).patch})" for n in MODEL_PRESETS
               if preset_model_config(n).vision == "vit" and args.image_size % preset_model_config(n).patch]
        if bad:
            raise UserError(f"--image-size {args.image_size} is not a multiple of the patch size of "
                            f"{', '.join(bad)}")
    print(f"{'preset':<8} {'vocab':>6} {'image':>5} {'vision':>12} {'projector':>10} {'lm':>12} "
          f"{'embeddings':>11} {'total':>13} {'GFLOP/tok':>9}")
    for name in MODEL_PRESETS:
        whole = PRESETS.get(name, {})
        vocab = args.vocab or whole.get("tokenizer", {}).get("text_vocab", 2048) + 5 + 256
        image = args.image_size or whole.get("sim", {}).get("image_size", 128)
        cfg = preset_model_config(name)
        c = param_breakdown(cfg, vocab, image)
        total = sum(c.values())
        seq = num_patches(cfg, image) + 256
        gf = model_flops_per_token(cfg, seq, vocab, image) / 1e9
        print(f"{name:<8} {vocab:>6} {image:>5} {c['vision']:>12,} {c['projector']:>10,} {c['lm']:>12,} "
              f"{c['embeddings']:>11,} {total:>13,} {gf:>9.2f}")
    return 0


def _tower_states(args) -> int:
    import numpy as np

    from ecot_jax.fsutil import atomic_save_npy
    from ecot_jax.model.tower_weights import tower_states

    if not args.pixels or not args.out:
        raise UserError("--tower-states needs --pixels P.npy and --out S.npy")
    try:
        pixels = np.load(args.pixels, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise UserError(f"--pixels {args.pixels}: cannot read a .npy array ({e})") from None
    states = tower_states(args.tower_states, pixels)
    atomic_save_npy(args.out, states)
    print(f"{args.out}: hidden states {list(states.shape)} (embeddings + {states.shape[0] - 1} blocks, batch, "
          f"tokens, width) of {args.tower_states}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
