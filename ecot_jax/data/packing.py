"""Sequence packing: several samples per row of the LM, each its own segment.

Without packing, every sample is one row [image tokens ; text tokens ; pad] and a batch pads to
its longest text: recipes that mix long and short layouts (ecot, dropout, scaffold, cotrain,
thinking) spend most of their positions on padding. A packed batch lays the same samples end
to end instead:

    row 0:  [img_a text_a][img_c text_c][img_f text_f] pad
    row 1:  [img_b text_b][img_d text_d][img_e text_e] pad pad

Each segment is one sample's whole sequence, image tokens first, exactly as unpacked; it
attends only to itself (block-diagonal causal attention: `segment_ids`), its rotary positions
restart at 0 (`positions`), and its image tokens are the sample's own ViT tokens, gathered into
the row (`image_slots`: index `j * P + p` of patch p of the group's sample j, -1 at text and
pad positions). So each sample's logits are those of the unpacked model, to float tolerance.

Groups. The local batch of B samples is cut into `groups` consecutive groups of B/groups
samples, each packed into its own R = ceil(B / groups / samples_per_row) rows, and every array
gets a leading group axis: images u8[G, B/G, H, W, 3], the token arrays [G, R, T]. A row
references only its own group's images, so the trainer shards and splits (gradient
accumulation) along the group axis as it does along the batch axis: with G = (data*fsdp
shards) x grad_accum, every device's rows gather from its own images, and each micro-batch
holds the samples (and the same images, in the same order) it holds unpacked.

Placement. Rows are balanced by longest-processing-time: segments in decreasing length (ties:
sample order) each go to the row with the least tokens so far (ties: the first); within a row
segments keep sample order. The row length T is the longest row rounded up to a multiple of
`granule` (one compiled program per length that occurs; the row loads concentrate near the
mean, so few do). Every sample of the batch is placed exactly once.

Loss. The trainer's loss is the mean over the batch's target tokens (sum of per-token
cross-entropies / number of targets), which does not depend on how the targets are arranged in
rows: packed and unpacked batches give the same loss and the same gradient (float tolerance).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

# The packed token arrays and their pad values (image_slots: -1, no image token).
PACKED_KEYS = {"tokens": None, "loss_mask": False, "kind": 0, "segment_ids": 0, "positions": 0, "image_slots": -1}
GRANULE = 64  # packed row lengths are multiples of this many tokens (image and text)


def rows_per_group(batch: int, groups: int, samples_per_row: int) -> int:
    """Rows of each group: ceil(samples of a group / samples_per_row)."""
    if samples_per_row < 2:
        raise ValueError(f"samples_per_row must be >= 2 to pack (1: no packing), got {samples_per_row}")
    if groups < 1 or batch % groups:
        raise ValueError(f"the local batch of {batch} samples must divide into {groups} packing groups (data*fsdp "
                         f"shards per process x train.grad_accum); choose train.batch_size as a multiple of it")
    return max(1, math.ceil(batch // groups / samples_per_row))


def place(sizes: Sequence[int], rows: int) -> list[list[int]]:
    """Longest-first balanced placement of items of `sizes` into `rows` rows: per row, the
    indices of its items in increasing order."""
    load = [0] * rows
    members: list[list[int]] = [[] for _ in range(rows)]
    for i in sorted(range(len(sizes)), key=lambda i: (-int(sizes[i]), i)):
        r = min(range(rows), key=lambda r: (load[r], r))
        load[r] += int(sizes[i])
        members[r].append(i)
    return [sorted(m) for m in members]


def pack_layouts(layouts: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], image_tokens: int,
                 samples_per_row: int, groups: int = 1, pad_id: int = 0, granule: int = GRANULE) -> tuple[dict, dict]:
    """Pack the layouts (tokens, loss_mask, kind) of a local batch, in batch order; see the
    module docstring. Returns (arrays, info): arrays tokens/loss_mask/kind/segment_ids/
    positions/image_slots of shape [G, R, T]; info: `length` T, `rows` R, `real_tokens` (image
    and text tokens of all samples) and `placement` int[B, 3] (group, row, offset of the
    sample's first image token)."""
    b = len(layouts)
    if image_tokens < 0:
        raise ValueError(f"image_tokens must be >= 0, got {image_tokens}")
    rows = rows_per_group(b, groups, samples_per_row)
    per = b // groups
    sizes = [image_tokens + len(tok) for tok, _, _ in layouts]
    plans = [place(sizes[g * per:(g + 1) * per], rows) for g in range(groups)]
    longest = max(sum(sizes[g * per + i] for i in row) for g, plan in enumerate(plans) for row in plan)
    length = int(math.ceil(longest / granule) * granule)
    shape = (groups, rows, length)
    out = {"tokens": np.full(shape, pad_id, np.int32), "loss_mask": np.zeros(shape, bool),
           "kind": np.zeros(shape, np.int8), "segment_ids": np.zeros(shape, np.int32),
           "positions": np.zeros(shape, np.int32), "image_slots": np.full(shape, -1, np.int32)}
    placement = np.zeros((b, 3), np.int64)
    p = image_tokens
    for g, plan in enumerate(plans):
        for r, row in enumerate(plan):
            at = 0
            for s, j in enumerate(row):
                tok, lm, kd = layouts[g * per + j]
                n = len(tok)
                placement[g * per + j] = (g, r, at)
                out["segment_ids"][g, r, at:at + p + n] = s + 1
                out["positions"][g, r, at:at + p + n] = np.arange(p + n)
                out["image_slots"][g, r, at:at + p] = j * p + np.arange(p)
                out["tokens"][g, r, at + p:at + p + n] = tok
                out["loss_mask"][g, r, at + p:at + p + n] = lm
                out["kind"][g, r, at + p:at + p + n] = kd
                at += p + n
    info = {"length": length, "rows": rows, "real_tokens": int(sum(sizes)), "placement": placement}
    return out, info


def pad_packed(batch: dict, length: int) -> dict:
    """Pad a packed host batch's token arrays on the right to `length` (multi-process bucket
    sync); pad positions belong to no segment (0) and hold no image token (-1)."""
    cur = batch["tokens"].shape[-1]
    if length == cur:
        return batch
    if length < cur:
        raise ValueError(f"cannot pad a packed batch of length {cur} down to {length}")
    out = dict(batch)
    for k, fill in PACKED_KEYS.items():
        a = batch[k]
        pad = np.full(a.shape[:-1] + (length - cur,), 0 if fill is None else fill, a.dtype)
        out[k] = np.concatenate([a, pad], axis=-1)
    return out


def unpack_logits(logits: np.ndarray, placement: np.ndarray, image_tokens: int, text_lengths: Sequence[int]) -> list:
    """Per sample, the logits at its text positions [L_i, V] from packed logits [G, R, T, V]
    (tests and tools: compare with the unpacked model's)."""
    return [logits[g, r, at + image_tokens:at + image_tokens + n] for (g, r, at), n in zip(placement, text_lengths)]
