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

Row length and rows. A packed row is as long as the batch's unpacked rows: T = P + the
bucket of its longest layout (so no row attends over more positions than unpacked; the dense
segment mask costs T^2 per row, and longer rows would cost more attention per token than they
save in padding). Segments are placed first-fit in decreasing length (ties: sample order), each
into the first row with room; within a row they keep sample order. The row count is rounded up
to a multiple of ceil(S / ROW_STEPS) for a group of S samples, so at most ROW_STEPS row counts
(compiled programs) per length occur; the extra rows are padding. Every sample of the batch is
placed exactly once.

Groups. The local batch of B samples is cut into `groups` consecutive groups of S = B/groups
samples, each packed into the same number of rows R, and every array gets a leading group
axis: images u8[G, S, H, W, 3], the token arrays [G, R, T]. A row references only its own
group's images, so the trainer shards and splits (gradient accumulation) along the group axis
as it does along the batch axis: with G = (data*fsdp shards) x grad_accum, every device's rows
gather from its own images, and each micro-batch holds the samples (and the same images, in
the same order) it holds unpacked. Several processes agree on R and T as they agree on the
unpacked length (`bucket_sync`: the largest), padding rows and positions.

Loss. The trainer's loss is the mean over the batch's target tokens (sum of per-token
cross-entropies / number of targets), which does not depend on how the targets are arranged in
rows: packed and unpacked batches give the same loss and the same gradient (float tolerance).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np

# The packed token arrays and their pad values (image_slots: -1, no image token).
PACKED_KEYS = {"tokens": 0, "loss_mask": False, "kind": 0, "segment_ids": 0, "positions": 0, "image_slots": -1}
ROW_STEPS = 8  # row counts are multiples of ceil(group samples / ROW_STEPS)


def group_size(batch: int, groups: int) -> int:
    """Samples per packing group; ValueError unless `groups` divides the local batch."""
    if groups < 1 or batch % groups:
        raise ValueError(f"the local batch of {batch} samples must divide into {groups} packing groups (data*fsdp "
                         f"shards per process x train.grad_accum); choose train.batch_size as a multiple of it")
    return batch // groups


def place(sizes: Sequence[int], capacity: int) -> list[list[int]]:
    """First-fit-decreasing placement of items of `sizes` (each <= capacity) into rows of
    `capacity`: per row, the indices of its items in increasing order."""
    load: list[int] = []
    members: list[list[int]] = []
    for i in sorted(range(len(sizes)), key=lambda i: (-int(sizes[i]), i)):
        n = int(sizes[i])
        if n > capacity:
            raise ValueError(f"a segment of {n} tokens does not fit a packed row of {capacity}")
        r = next((r for r, used in enumerate(load) if used + n <= capacity), None)
        if r is None:
            load.append(0)
            members.append([])
            r = len(load) - 1
        load[r] += n
        members[r].append(i)
    return [sorted(m) for m in members]


def round_rows(rows: int, group: int) -> int:
    """`rows` rounded up to a multiple of ceil(group / ROW_STEPS), at most `group`."""
    step = max(1, math.ceil(group / ROW_STEPS))
    return min(group, int(math.ceil(rows / step) * step))


def pack_layouts(layouts: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], image_tokens: int, length: int,
                 groups: int = 1, pad_id: int = 0, rows: int = 0) -> tuple[dict, dict]:
    """Pack the layouts (tokens, loss_mask, kind) of a local batch, in batch order, into rows of
    `length` positions (at least image_tokens + the longest layout); see the module docstring.
    `rows` > 0 asks for at least that many rows per group. Returns (arrays, info): arrays
    tokens/loss_mask/kind/segment_ids/positions/image_slots of shape [G, R, T]; info: `length`
    T, `rows` R, `real_tokens` (image and text tokens of all samples) and `placement` int[B, 3]
    (group, row, offset of the sample's first image token)."""
    b = len(layouts)
    if image_tokens < 0:
        raise ValueError(f"image_tokens must be >= 0, got {image_tokens}")
    per = group_size(b, groups)
    sizes = [image_tokens + len(tok) for tok, _, _ in layouts]
    plans = [place(sizes[g * per:(g + 1) * per], length) for g in range(groups)]
    n_rows = max(round_rows(max(len(plan) for plan in plans), per), int(rows))
    shape = (groups, n_rows, int(length))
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
    info = {"length": int(length), "rows": n_rows, "real_tokens": int(sum(sizes)), "placement": placement}
    return out, info


def pad_packed(batch: dict, length: int, rows: Optional[int] = None) -> dict:
    """Pad a packed host batch's token arrays to `length` positions and `rows` rows per group
    (multi-process sync); pad positions belong to no segment (0) and hold no image token (-1)."""
    g, cur_rows, cur = batch["tokens"].shape
    rows = cur_rows if rows is None else int(rows)
    if (length, rows) == (cur, cur_rows):
        return batch
    if length < cur or rows < cur_rows:
        raise ValueError(f"cannot pad a packed batch of {cur_rows} rows x {cur} down to {rows} x {length}")
    out = dict(batch)
    for k, fill in PACKED_KEYS.items():
        a = np.full((g, rows, length), fill, batch[k].dtype)
        a[:, :cur_rows, :cur] = batch[k]
        out[k] = a
    return out


def unpack_logits(logits: np.ndarray, placement: np.ndarray, image_tokens: int, text_lengths: Sequence[int]) -> list:
    """Per sample, the logits at its text positions [L_i, V] from packed logits [G, R, T, V]
    (tests and tools: compare with the unpacked model's)."""
    return [logits[g, r, at + image_tokens:at + image_tokens + n] for (g, r, at), n in zip(placement, text_lengths)]
