"""Speculative greedy decoding with drafts looked up in a reference token sequence.

In a rollout a policy's reasoning at one decision repeats most of its previous decision's
(the same task, plan and subtask for many decisions), so the next tokens can be guessed
without a draft model: `SpeculativeDecoder` takes a reference sequence per row (e.g. that
row's previous generated tokens) and, at every loop step,

1. drafts `speculate` = k tokens: it looks up the row's last `ngram` generated tokens in the
   reference and copies the k tokens that follow there, taking the occurrence nearest to
   where the last draft ended, among those after the last rejected draft token if any (else
   repetitive text keeps proposing the token just rejected); without a match, the tokens at
   the same offset as the last draft's;
2. feeds the last generated token and the k drafted ones in ONE forward pass over the KV
   cache (`VLA.verify_step`: k + 1 queries at consecutive positions, causal among themselves);
3. chooses, position by position, the token plain greedy decoding would choose there under
   the same rules (`Decoder._masked` and `Decoder._commit`: action ids masked before the
   marker, `min_new_tokens`, the marker forced near `max_new_tokens`, actions after it, eos
   once done), accepts the longest prefix of the draft equal to those choices and keeps the
   model's own token after it: 1 to k + 1 tokens per step, per row.

Cache slots of rejected tokens are overwritten by the next step (the next feed starts at the
first rejected position) and are never attended before that (the valid length is the feed's
start). A wrong or empty draft costs speed only: every kept token is the argmax of the
model's logits at that position, so with temperature 0 the output equals `Decoder`'s: the
same tokens, num_tokens and codes (tests/test_speculative.py, on random models). The one
difference: the verify pass computes k + 1 positions in one matmul where the plain loop
computes one, so logits agree to float rounding, not bit for bit; a row whose two best logits
tie to within that rounding may choose the other one (as plain decoding itself may at another
batch size). `steps` counts verify passes.

Temperature > 0 falls back to the plain path (`Decoder.__call__`), as does a call without a
reference (`draft=None`).

    dec = SpeculativeDecoder(cfg.model, vocab, image_size, action_base, 256, marker_id, eos_id,
                             speculate=4)
    out = dec(params, images, prefix, lengths, rng, 400, draft=prev.tokens, draft_lengths=prev.num_tokens)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ecot_jax.model.decode import Decoded, Decoder, _grow
from ecot_jax.model.vla import VLA


class SpeculativeDecoder(Decoder):
    """`Decoder` whose greedy calls with a reference (`draft`) verify `speculate` drafted
    tokens per forward pass; compiled once per (batch, prefix_len, reference length,
    max_new_tokens, min_new_tokens)."""

    def __init__(self, *args, speculate: int = 4, ngram: int = 3, **kwargs):
        super().__init__(*args, **kwargs)
        if speculate < 1:
            raise ValueError(f"speculate={speculate} must be >= 1 (drafted tokens per verify pass)")
        if ngram < 1:
            raise ValueError(f"ngram={ngram} must be >= 1 (generated tokens looked up in the reference)")
        self.speculate, self.ngram = int(speculate), int(ngram)
        self._spec_jit = jax.jit(self._speculate, static_argnames=("max_new_tokens", "min_new_tokens"))

    def __call__(self, params, images, prefix_tokens, prefix_lengths, rng, max_new_tokens: int,
                 temperature: float = 0.0, min_new_tokens: int = 0, draft=None, draft_lengths=None) -> Decoded:
        """As `Decoder.__call__`; `draft` int32 [B, R] is each row's reference sequence and
        `draft_lengths[B]` its valid length (0: nothing to draft from; ids outside the
        vocabulary are clipped into it: they only make drafts wrong)."""
        if draft is None or temperature > 0:
            return super().__call__(params, images, prefix_tokens, prefix_lengths, rng, max_new_tokens,
                                    temperature, min_new_tokens)
        images, prefix_tokens, prefix_lengths = self._checked(images, prefix_tokens, prefix_lengths, max_new_tokens,
                                                              temperature, min_new_tokens)
        draft = jnp.asarray(draft, jnp.int32)
        b = images.shape[0]
        if draft.ndim != 2 or draft.shape[0] != b or draft.shape[1] < 1:
            raise ValueError(f"draft must be int32 [B={b}, R >= 1], got {draft.shape}")
        draft_lengths = (jnp.full((b,), draft.shape[1], jnp.int32) if draft_lengths is None
                         else jnp.asarray(draft_lengths, jnp.int32))
        if draft_lengths.shape != (b,):
            raise ValueError(f"draft_lengths must be int32 [B={b}], got {draft_lengths.shape}")
        return self._spec_jit(params, images, prefix_tokens, prefix_lengths, rng, draft, draft_lengths,
                              max_new_tokens=int(max_new_tokens), min_new_tokens=int(min_new_tokens))

    def compiled_count(self) -> int:
        return super().compiled_count() + self._spec_jit._cache_size()

    # -- internals -------------------------------------------------------------------------
    def _draft(self, out, n, ref, ref_len, shift, rejected):
        """The next k tokens of every row: out [B, max_new] generated so far (n [B] of them),
        ref [B, R] the reference (ref_len [B] valid), shift [B] = reference index - generated
        index of the last draft, rejected [B] = reference index of the last rejected draft
        token (-1: none). Returns (draft [B, k], its reference index [B])."""
        k, g = self.speculate, self.ngram
        b, r = ref.shape
        rows = jnp.arange(b)[:, None]
        key = out[rows, jnp.clip(n[:, None] - g + jnp.arange(g)[None, :], 0, out.shape[1] - 1)]  # [B, g]
        # match[b, q]: the g reference tokens before index q equal the last g generated ones
        padded = jnp.concatenate([jnp.full((b, g), -1, jnp.int32), jnp.where(
            jnp.arange(r)[None, :] < ref_len[:, None], ref, -1)], axis=1)  # [B, g + R]
        q = jnp.arange(r + 1)[None, :]
        match = jnp.ones((b, r + 1), bool)
        for t in range(g):
            match = match & (padded[:, t:t + r + 1] == key[:, t:t + 1])
        match = match & (n[:, None] >= g)
        target = (n + shift)[:, None]
        far = 2 * (r + 2)  # behind the last rejection: only when nothing after it matches
        dist = jnp.abs(q - target) + jnp.where(q > rejected[:, None], 0, far)
        dist = jnp.where(match, dist, 2 * far)
        best = jnp.argmin(dist, axis=1).astype(jnp.int32)
        start = jnp.where(jnp.any(match, axis=1), best, jnp.clip(target[:, 0], 0, r))
        idx = start[:, None] + jnp.arange(k)[None, :]
        tokens = ref[rows, jnp.clip(idx, 0, r - 1)]
        tokens = jnp.where(idx < ref_len[:, None], jnp.clip(tokens, 0, self.vocab_size - 1), self.eos_id)
        return tokens, start

    def _speculate(self, params, images, prefix, lengths, rng, ref, ref_len, *, max_new_tokens, min_new_tokens):
        params = self._cast(params)
        b, lp = prefix.shape
        p, k = self.num_image_tokens, self.speculate
        st, cache = self._prefill(params, images, prefix, lengths, jnp.float32(0), rng, max_new_tokens,
                                  min_new_tokens)
        rows = jnp.arange(b)
        offsets = jnp.arange(k + 1)

        def body(carry):
            steps, st, shift, rejected, cache = carry
            n = st["n_gen"]  # tokens generated; the last one, st["token"], is fed first
            draft, at = self._draft(st["out"], n, ref, ref_len, shift, rejected)
            start = p + lengths + n - 1
            feed = jnp.concatenate([st["token"][:, None], draft], axis=1)  # [B, k + 1]
            logits, (k_new, v_new) = self.model.apply(params, feed, start, cache, method=VLA.verify_step)
            slots = start[:, None] + offsets[None, :]
            cache = (cache[0].at[:, rows[:, None], slots].set(k_new.astype(cache[0].dtype), mode="drop"),
                     cache[1].at[:, rows[:, None], slots].set(v_new.astype(cache[1].dtype), mode="drop"))
            live = started = ~st["done"]
            accepted = jnp.zeros_like(n)
            for j in range(k + 1):  # token n + j, valid while the draft so far was accepted
                masked = self._masked(logits[:, j], st, n + j, min_new_tokens)
                token = jnp.argmax(masked, axis=-1).astype(jnp.int32)
                new = self._commit(st, token, n + j, max_new_tokens)
                st = jax.tree_util.tree_map(
                    lambda a, c: jnp.where(live.reshape((-1,) + (1,) * (a.ndim - 1)), a, c), new, st)
                if j < k:
                    live = live & (new["token"] == draft[:, j])
                    accepted = accepted + live.astype(jnp.int32)
            rejected = jnp.where(started & ~live, at + accepted, rejected)
            # the reference pointer moves past the tokens kept (a rejected one counts as replaced)
            shift = jnp.where(started, at - n, shift)
            return steps + 1, st, shift, rejected, cache

        # a step feeds slots up to p + len + n - 1 + k: with n <= end, p + lp + end + k slots
        steps, shift, rejected = jnp.int32(0), jnp.zeros((b,), jnp.int32), jnp.full((b,), -1, jnp.int32)
        for end in self.segments(max_new_tokens):
            cache = _grow(cache, p + lp + end + k)

            def cond(carry, end=end):
                st = carry[1]
                return ~jnp.all(st["done"]) & jnp.all(st["done"] | (st["n_gen"] <= end))

            steps, st, shift, rejected, cache = jax.lax.while_loop(cond, body, (steps, st, shift, rejected, cache))
        return Decoded(tokens=st["out"], num_tokens=st["n_gen"], codes=st["codes"], steps=steps)
