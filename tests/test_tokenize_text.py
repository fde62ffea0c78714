"""Text tokenizer: BPE round trips on ECoT reasoning strings, special/action ids, save/load."""

import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

from ecot_jax.tokenize.text import TextTokenizer

OBJECTS = ["black bowl", "plate", "ketchup", "alphabet soup", "cream cheese", "wine bottle", "top drawer"]
MOVES = ["move left", "move right, close gripper", "move forward left down", "move up, tilt down, rotate clockwise",
         "move back slowly", "stop", "open gripper"]


def reasoning_string(rng) -> str:
    a, b = rng.choice(OBJECTS, 2, replace=False)
    plan = {str(i): s for i, s in enumerate([f"move to the {a}", f"grasp the {a}", f"move to the {b}",
                                             f"place the {a} on the {b}"])}
    boxes = {f"{o} {int(rng.integers(1, 3))}": [[int(v) for v in rng.integers(0, 128, 2)],
                                                 [int(v) for v in rng.integers(128, 256, 2)]]
             for o in rng.choice(OBJECTS, 3, replace=False)}
    move = MOVES[int(rng.integers(len(MOVES)))]
    return (f"PLAN: {plan} VISIBLE OBJECTS: {boxes} SUBTASK REASONING: The {a} is not yet grasped. "
            f"SUBTASK: grasp the {a} MOVE REASONING: The gripper is above the {a}, thus the robot should {move}. "
            f"MOVE: {move} GRIPPER POSITION: [{int(rng.integers(256))}, {int(rng.integers(256))}]")


@pytest.fixture(scope="module")
def corpus():
    rng = np.random.default_rng(0)
    texts = [reasoning_string(rng) for _ in range(200)]
    texts += [f"put the {a} on the {b}" for a in OBJECTS for b in OBJECTS if a != b]
    return texts


@pytest.fixture(scope="module")
def tok(corpus):
    return TextTokenizer.train(corpus, vocab_size=600, num_action_codes=256)


def test_round_trip_reasoning(tok, corpus):
    example = ("PLAN: {'0': 'move to the black bowl', '1': 'grasp the black bowl'} VISIBLE OBJECTS: "
               "{'black bowl 1': [[12, 40], [30, 55]]} SUBTASK: grasp the black bowl MOVE: move left, close gripper "
               "GRIPPER POSITION: [40, 51]")
    for text in [example] + corpus[:50] + ["unseen words: zebra quokka 日本語 ünïcödé \t\n tabs"]:
        ids = tok.encode(text)
        assert all(isinstance(i, int) for i in ids)
        assert tok.decode(ids) == text
    # BPE actually compresses the training distribution (far fewer tokens than bytes).
    assert len(tok.encode(example)) < len(example.encode()) / 2.5
    assert tok.encode_batch(corpus[:20]) == [tok.encode(t) for t in corpus[:20]]


def test_thinking_and_special_ids_never_come_from_text(tok, corpus):
    tricky = [" .", ". .", " . . . .", "a . b", "..", " .\n", "<|ecot_think|>", "<|ecot_action|> ACTION: ",
              "<|ecot_eos|><|ecot_pad|>", "<|ecot_act_5|>"] + corpus
    special = set(tok.special_ids())
    assert tok.think_id in special and tok.action_marker_id in special
    for ids in tok.encode_batch(tricky):
        assert tok.think_id not in ids
        assert not special.intersection(ids)
    for text in tricky:
        assert tok.decode(tok.encode(text)) == text


def test_vocabulary_layout(tok):
    controls = [tok.pad_id, tok.bos_id, tok.eos_id, tok.action_marker_id, tok.think_id]
    assert len(set(controls)) == 5
    assert tok.action_ids.dtype == np.int32 and tok.action_ids.shape == (256,)
    # OpenVLA style: action ids are the last entries of the vocabulary, contiguous.
    assert tok.action_ids[-1] == tok.vocab_size - 1
    assert np.all(np.diff(tok.action_ids) == 1)
    assert max(controls) < tok.action_ids[0]
    assert tok.vocab_size == tok.hf_tokenizer.get_vocab_size(with_added_tokens=True)
    assert tok.bpe_vocab_size <= 600
    codes = np.array([0, 7, 255])
    assert np.array_equal(tok.code_to_id(codes), tok.action_ids[codes])
    assert np.array_equal(tok.id_to_code(tok.code_to_id(codes)), codes)
    jcodes = jnp.asarray(codes, jnp.int32)
    assert np.array_equal(np.asarray(tok.id_to_code(tok.code_to_id(jcodes))), codes)
    assert np.array_equal(np.asarray(tok.is_action_id(jnp.array([tok.think_id, int(tok.action_ids[3])]))),
                          [False, True])


def test_decode_skips_or_shows_specials(tok):
    ids = ([tok.bos_id] + tok.encode("pick up the plate") + [tok.think_id] * 2 + [tok.action_marker_id]
           + tok.code_to_id(np.array([3, 200])).tolist() + [tok.eos_id, tok.pad_id])
    assert tok.decode(ids) == "pick up the plate"
    assert tok.decode(ids, skip_special=False) == "pick up the plate . . ACTION:<a3><a200>"


def test_save_load_round_trip(tok, corpus, tmp_path):
    tok.save(str(tmp_path / "tk"))
    assert sorted(os.listdir(tmp_path / "tk")) == ["special_tokens.json", "tokenizer.json"]
    meta = json.loads((tmp_path / "tk" / "special_tokens.json").read_text())
    assert meta["ids"]["think_id"] == tok.think_id and meta["num_action_codes"] == 256
    for path in (tmp_path / "tk", tmp_path / "tk" / "tokenizer.json"):
        t2 = TextTokenizer.load(str(path))
        assert (t2.vocab_size, t2.think_id, t2.action_marker_id, t2.action_base) == \
            (tok.vocab_size, tok.think_id, tok.action_marker_id, tok.action_base)
        assert t2.encode_batch(corpus[:10]) == tok.encode_batch(corpus[:10])
        assert t2.think_id not in t2.encode(" . .")


def test_load_user_tokenizer_json_adds_tokens(corpus, tmp_path):
    # A user's byte-level BPE with its own added special tokens (like Qwen2's <|endoftext|>).
    user = Tokenizer(models.BPE())
    user.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    user.decoder = decoders.ByteLevel()
    user.train_from_iterator(corpus, trainers.BpeTrainer(vocab_size=400, show_progress=False,
                                                         special_tokens=["<|endoftext|>", "<|im_start|>"],
                                                         initial_alphabet=pre_tokenizers.ByteLevel.alphabet()))
    path = tmp_path / "user_tokenizer.json"
    user.save(str(path))
    n_user = user.get_vocab_size(with_added_tokens=True)
    tok = TextTokenizer.load(str(path), num_action_codes=16)
    assert tok.vocab_size == n_user + 5 + 16
    assert tok.action_base == n_user + 5 and tok.action_ids[-1] == tok.vocab_size - 1
    assert tok.encode(corpus[0]) == user.encode(corpus[0]).ids  # the user's ids are unchanged
    assert tok.decode(tok.encode(corpus[0])) == corpus[0]
    # The user's own special tokens: plain text by default, their ids on request (chat templates).
    im_start = tok.token_to_id("<|im_start|>")
    assert im_start == user.token_to_id("<|im_start|>")
    assert im_start not in tok.encode("<|im_start|>user")
    assert tok.encode("<|im_start|>user", allow_special=True)[0] == im_start
    assert tok.encode_batch(["<|ecot_think|>"], allow_special=True) == [[tok.think_id]]
    tok.save(str(tmp_path / "saved"))
    assert TextTokenizer.load(str(tmp_path / "saved")).action_base == tok.action_base


def test_bad_inputs(tmp_path, corpus):
    with pytest.raises(ValueError, match="vocab_size"):
        TextTokenizer.train(corpus, vocab_size=10)
    with pytest.raises(ValueError, match="empty"):
        TextTokenizer.train([], vocab_size=300)
    with pytest.raises(TypeError):
        TextTokenizer.train("one string", vocab_size=300)
    with pytest.raises(FileNotFoundError, match="tokenizer.json"):
        TextTokenizer.load(str(tmp_path / "missing"))
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a valid"):
        TextTokenizer.load(str(tmp_path / "bad.json"))


def test_from_config(corpus, tok, tmp_path):
    from ecot_jax.config import TokenizerConfig
    from ecot_jax.tokenize.text import text_tokenizer_from_config

    t = text_tokenizer_from_config(TokenizerConfig(text_vocab=500, action="bins", bins=64), corpus)
    assert t.num_action_codes == 64 and t.bpe_vocab_size <= 500
    tok.save(str(tmp_path / "tk"))
    t2 = text_tokenizer_from_config(TokenizerConfig(text_path=str(tmp_path / "tk"), vq_codes=256))
    assert t2.action_base == tok.action_base
    with pytest.raises(ValueError, match="action codes"):
        text_tokenizer_from_config(TokenizerConfig(text_path=str(tmp_path / "tk"), vq_codes=16))
    with pytest.raises(ValueError, match="vq or bins"):
        text_tokenizer_from_config(TokenizerConfig(action="fast"), corpus)
