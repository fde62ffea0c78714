"""Text tokenizer: a byte-level BPE (Hugging Face `tokenizers`) plus ecot_jax's special tokens.

The vocabulary is laid out OpenVLA-style: the BPE (trained on the dataset's instructions and
reasoning strings, or a user's `tokenizer.json`) first, then pad, bos, eos, the `ACTION:`
marker and the thinking token, then one id per action code at the very end, so that
`id = action_base + code`.

    tok = TextTokenizer.train(texts, vocab_size=1024)
    ids = tok.encode("PLAN: ... MOVE: move left")     # no bos/eos: the recipes add them
    tok.save("ckpt/tokenizer"); tok = TextTokenizer.load("ckpt/tokenizer")

Every added token is a *special* token and `encode` never matches special tokens in the
input text, so data can never produce a control id: in particular the thinking token (the
paper's " ." filler) is only ever inserted by the recipes, and encoding " ." or ". ." gives
ordinary BPE ids.
"""

from __future__ import annotations

import json
import os
from typing import Iterable, Optional, Sequence

import numpy as np

try:
    from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers, trainers
except ImportError as e:  # tokenizers 1.0.0 reworked its bindings and has no `trainers`
    import tokenizers as _tk

    raise ImportError(f"ecot_jax needs the tokenizers package's BPE trainer, which tokenizers "
                      f"{getattr(_tk, '__version__', '?')} lacks ({e}); install a 0.x release: "
                      "pip install 'tokenizers>=0.20,<1.0'") from e

from ecot_jax.fsutil import atomic_write_text

TOKENIZER_FILE = "tokenizer.json"
SPECIALS_FILE = "special_tokens.json"
FORMAT_VERSION = 1

# Token contents of our special tokens (chosen so they cannot clash with a user's vocabulary).
PAD, BOS, EOS = "<|ecot_pad|>", "<|ecot_bos|>", "<|ecot_eos|>"
ACTION_MARKER, THINK = "<|ecot_action|>", "<|ecot_think|>"
CONTROL_TOKENS = (PAD, BOS, EOS, ACTION_MARKER, THINK)
# What `decode(..., skip_special=False)` shows for a control token (the paper's surface forms).
_SHOWN = {PAD: "", BOS: "", EOS: "", ACTION_MARKER: " ACTION:", THINK: " ."}


def action_token(code: int) -> str:
    """The token content of action code `code`."""
    return f"<|ecot_act_{code}|>"


class TextTokenizer:
    """A HF `tokenizers.Tokenizer` with our control and action ids attached (see module doc)."""

    def __init__(self, tokenizer: Tokenizer, num_action_codes: int = 256):
        if not isinstance(num_action_codes, (int, np.integer)) or num_action_codes < 1:
            raise ValueError(f"num_action_codes must be a positive int, got {num_action_codes!r}")
        self._tok = tokenizer
        self.num_action_codes = int(num_action_codes)
        ids = self._attach_specials()
        self.pad_id, self.bos_id, self.eos_id, self.action_marker_id, self.think_id = ids
        self.action_base = int(self._tok.token_to_id(action_token(0)))
        self.vocab_size = int(self._tok.get_vocab_size(with_added_tokens=True))
        self._tok.encode_special_tokens = True  # text never produces a special id
        # A twin that does match special tokens in text (e.g. a user's chat-template markers).
        self._tok_specials = Tokenizer.from_str(self._tok.to_str())
        self._tok_specials.encode_special_tokens = False
        self._special_ids = frozenset(self.special_ids())
        self._shown = {self._tok.token_to_id(t): _SHOWN[t] for t in CONTROL_TOKENS}

    # -- construction ------------------------------------------------------------------
    @classmethod
    def train(cls, texts: Iterable[str], vocab_size: int, num_action_codes: int = 256) -> "TextTokenizer":
        """Train a byte-level BPE of `vocab_size` entries (before specials/actions) on `texts`.

        The BPE may come out smaller than `vocab_size` when the corpus has fewer distinct
        merges; `tok.vocab_size` is always the true total.
        """
        if not isinstance(vocab_size, (int, np.integer)) or vocab_size < 257:
            raise ValueError(f"vocab_size must be an int >= 257 (256 bytes + merges), got {vocab_size!r}")
        if isinstance(texts, str):
            raise TypeError("texts must be an iterable of strings, not one string")
        tok = Tokenizer(models.BPE())
        tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
        tok.decoder = decoders.ByteLevel()
        trainer = trainers.BpeTrainer(vocab_size=int(vocab_size), min_frequency=2, show_progress=False,
                                      initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), special_tokens=[])
        n = [0]

        def counted():
            for t in texts:
                if not isinstance(t, str):
                    raise TypeError(f"texts must be strings, got {type(t).__name__}: {t!r:.80}")
                n[0] += 1
                yield t

        tok.train_from_iterator(counted(), trainer=trainer)
        if n[0] == 0:
            raise ValueError("cannot train a tokenizer on no text: texts was empty")
        return cls(tok, num_action_codes)

    @classmethod
    def load(cls, path: str, num_action_codes: Optional[int] = None) -> "TextTokenizer":
        """Load a directory written by `save`, or a user's `tokenizer.json` (file or its dir).

        For a user's tokenizer our control and action tokens are appended as added tokens
        (`num_action_codes`, default 256). For a saved directory the recorded ids are checked.
        """
        path = os.fspath(path)
        if os.path.isdir(path):
            tok_file = os.path.join(path, TOKENIZER_FILE)
            specials_file = os.path.join(path, SPECIALS_FILE)
        else:
            tok_file, specials_file = path, None
        if not os.path.isfile(tok_file):
            raise FileNotFoundError(f"no tokenizer at {path!r}: expected a directory holding {TOKENIZER_FILE} "
                                    f"or a path to a tokenizer.json file")
        try:
            tok = Tokenizer.from_file(tok_file)
        except Exception as e:  # tokenizers raises a bare Exception on bad JSON
            raise ValueError(f"{tok_file} is not a valid Hugging Face tokenizer.json: {e}") from None
        saved = None
        if specials_file is not None and os.path.isfile(specials_file):
            with open(specials_file) as f:
                saved = json.load(f)
            num_action_codes = int(saved["num_action_codes"])
        out = cls(tok, 256 if num_action_codes is None else num_action_codes)
        if saved is not None:
            for key, val in saved["ids"].items():
                if getattr(out, key) != val:
                    raise ValueError(f"{specials_file}: {key}={val} but the tokenizer gives {getattr(out, key)}; "
                                     f"the directory is inconsistent, save it again")
        return out

    def _attach_specials(self) -> tuple[int, ...]:
        """Find our tokens in the vocabulary, or append them (controls, then actions last)."""
        names = list(CONTROL_TOKENS) + [action_token(c) for c in range(self.num_action_codes)]
        found = [self._tok.token_to_id(t) for t in names]
        if all(i is None for i in found):
            self._tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in names])
            found = [self._tok.token_to_id(t) for t in names]
        elif any(i is None for i in found):
            missing = [t for t, i in zip(names, found) if i is None]
            raise ValueError(f"tokenizer holds some of ecot_jax's special tokens but not {missing[:3]}... "
                             f"(num_action_codes={self.num_action_codes} may not match the saved tokenizer)")
        acts = np.asarray(found[len(CONTROL_TOKENS):])
        total = self._tok.get_vocab_size(with_added_tokens=True)
        if not (np.all(np.diff(acts) == 1) and acts[-1] == total - 1):
            raise ValueError(f"action tokens must be the last {self.num_action_codes} contiguous ids of the "
                             f"vocabulary (size {total}), found ids {acts[0]}..{acts[-1]}; "
                             f"does the tokenizer already hold more action codes?")
        return tuple(int(i) for i in found[: len(CONTROL_TOKENS)])

    # -- persistence -------------------------------------------------------------------
    def save(self, directory: str) -> None:
        """Write `tokenizer.json` and `special_tokens.json` (ids) into `directory`, atomically each."""
        os.makedirs(directory, exist_ok=True)
        atomic_write_text(os.path.join(directory, TOKENIZER_FILE), self._tok.to_str())
        meta = {
            "format_version": FORMAT_VERSION,
            "num_action_codes": self.num_action_codes,
            "vocab_size": self.vocab_size,
            "ids": {"pad_id": self.pad_id, "bos_id": self.bos_id, "eos_id": self.eos_id,
                    "action_marker_id": self.action_marker_id, "think_id": self.think_id,
                    "action_base": self.action_base},
        }
        atomic_write_text(os.path.join(directory, SPECIALS_FILE), json.dumps(meta, indent=1) + "\n")

    # -- encoding ----------------------------------------------------------------------
    def encode(self, text: str, allow_special: bool = False) -> list[int]:
        """Ids of `text` (no bos/eos added).

        By default special-token strings in the text are encoded as ordinary text, so data can
        never produce a control id; `allow_special=True` maps them to their ids (for trusted
        template text such as a backbone's chat markers).
        """
        if not isinstance(text, str):
            raise TypeError(f"encode expects a str, got {type(text).__name__}")
        tok = self._tok_specials if allow_special else self._tok
        return tok.encode(text, add_special_tokens=False).ids

    def encode_batch(self, texts: Sequence[str], allow_special: bool = False) -> list[list[int]]:
        """`encode` of each text (parallel in Rust)."""
        texts = list(texts)
        for t in texts:
            if not isinstance(t, str):
                raise TypeError(f"encode_batch expects strings, got {type(t).__name__}")
        tok = self._tok_specials if allow_special else self._tok
        return [e.ids for e in tok.encode_batch(texts, add_special_tokens=False)]

    def token_to_id(self, token: str) -> Optional[int]:
        """Id of one vocabulary entry (e.g. a user's `<|im_start|>`), or None."""
        return self._tok.token_to_id(token)

    def decode(self, ids: Iterable[int], skip_special: bool = True) -> str:
        """Text of `ids`; control and action ids are dropped (or shown, with skip_special=False)."""
        ids = [int(i) for i in np.asarray(ids).reshape(-1)]
        if skip_special:
            return self._tok.decode([i for i in ids if i not in self._special_ids], skip_special_tokens=True)
        out, run = [], []
        for i in ids:
            if i in self._special_ids:
                if run:
                    out.append(self._tok.decode(run, skip_special_tokens=False))
                    run = []
                out.append(self._shown[i] if i in self._shown else f"<a{i - self.action_base}>")
            else:
                run.append(i)
        if run:
            out.append(self._tok.decode(run, skip_special_tokens=False))
        return "".join(out)

    # -- action ids --------------------------------------------------------------------
    @property
    def action_ids(self) -> np.ndarray:
        """int32[num_action_codes]: the vocabulary id of each action code."""
        return np.arange(self.action_base, self.action_base + self.num_action_codes, dtype=np.int32)

    def code_to_id(self, codes):
        """Vocabulary ids of action codes (numpy or jax arrays; `action_base + code`)."""
        return codes + self.action_base

    def id_to_code(self, ids):
        """Action codes of vocabulary ids (numpy or jax arrays; `id - action_base`, unchecked)."""
        return ids - self.action_base

    def is_action_id(self, ids):
        """Boolean mask of which ids are action ids (numpy or jax arrays)."""
        return (ids >= self.action_base) & (ids < self.action_base + self.num_action_codes)

    def special_ids(self) -> list[int]:
        """Every id that never comes out of `encode`: controls, then actions."""
        return [self.pad_id, self.bos_id, self.eos_id, self.action_marker_id, self.think_id] + \
            self.action_ids.tolist()

    @property
    def bpe_vocab_size(self) -> int:
        """Size of the vocabulary before our added tokens."""
        return self.vocab_size - len(CONTROL_TOKENS) - self.num_action_codes

    @property
    def hf_tokenizer(self) -> Tokenizer:
        """The underlying `tokenizers.Tokenizer` (read-only use)."""
        return self._tok

    def __repr__(self) -> str:
        return (f"TextTokenizer(vocab_size={self.vocab_size}, bpe={self.bpe_vocab_size}, "
                f"actions={self.num_action_codes}@{self.action_base}, think_id={self.think_id})")


def num_action_codes(cfg) -> int:
    """Action codes the vocabulary needs for `cfg` (a TokenizerConfig): vq_codes or bins."""
    if cfg.action == "vq":
        return int(cfg.vq_codes)
    if cfg.action == "bins":
        return int(cfg.bins)
    raise ValueError(f"tokenizer.action={cfg.action!r}: must be vq or bins")


def text_tokenizer_from_config(cfg, texts: Optional[Iterable[str]] = None) -> TextTokenizer:
    """The run's text tokenizer: `cfg.text_path` (a user's tokenizer.json or a saved dir) if set,
    else a BPE of `cfg.text_vocab` trained on `texts` (instructions and reasoning strings)."""
    n = num_action_codes(cfg)
    if cfg.text_path:
        tok = TextTokenizer.load(cfg.text_path, num_action_codes=n)
        if tok.num_action_codes != n:
            raise ValueError(f"tokenizer at {cfg.text_path} has {tok.num_action_codes} action codes but "
                             f"tokenizer.action={cfg.action} needs {n}")
        return tok
    if texts is None:
        raise ValueError("no tokenizer.text_path and no texts to train a BPE on")
    return TextTokenizer.train(texts, vocab_size=cfg.text_vocab, num_action_codes=n)
