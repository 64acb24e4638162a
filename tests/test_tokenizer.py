"""The built-in tokenizer, the HF tokenizer.json loader, and the verifier prompt."""

import os
import re
import sys

import numpy as np
import pytest

from rmjax import actions, prompt as prompt_lib
from rmjax import tokenizer as tok_lib
from rmjax.errors import ConfigError, DataError
from rmjax.tokenizer import ByteTokenizer

V = 640  # the tiny preset's vocabulary

# DESIGN.md §3 "The verifier's prompt (paper, Appendix B)", copied as it is written there.
DESIGN_PROMPT = """
USER: <image> shows the current observation from the robot's wrist-mounted camera. The robot
manipulation arm is attempting to [instruction]. What action should the robot take to effectively
accomplish the task?
ASSISTANT: The robot should take the action [7 action tokens]
USER: Please evaluate the quality of the robot action.
ASSISTANT: The quality score of the robot action is
"""
DESIGN_MD = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "DESIGN.md")


def _squash(text: str) -> str:
    return re.sub(r"\s+", " ", text).strip()


# ---------------------------------------------------------------------------------------------
# Tokenizer


def test_byte_round_trip_and_llama_ids():
    tok = ByteTokenizer(V)
    for text in ["put the eggplant in the basket", "", "Ünïcödé ✓ 机器人", "a\nb\tc  d", "\x00\xff"]:
        ids = tok.encode(text, bos=True)
        assert ids[0] == tok_lib.BOS_ID and tok.decode(ids) == text
    # LLaMA's SentencePiece vocabulary: <0x41> ('A') is id 0x41 + 3.
    assert tok.encode("A") == [0x41 + 3] and tok.encode("\x00") == [3] and tok.encode("\u00ff") == [0xC3 + 3, 0xBF + 3]
    assert tok.decode([tok_lib.BOS_ID, 0x68 + 3, 0x69 + 3, tok_lib.EOS_ID]) == "hi"


def test_text_never_produces_action_ids():
    tok = ByteTokenizer(V)
    first, last = tok_lib.action_id_range(V)
    assert (first, last) == (V - 256, V - 1)
    every_byte = bytes(range(256)).decode("latin-1")  # 256 code points -> all 1- and 2-byte UTF-8 forms
    rng = np.random.default_rng(0)
    random_text = "".join(chr(c) for c in rng.integers(0, 0x10FFFF, 2000) if not 0xD800 <= c < 0xE000)
    for text in (every_byte, random_text):
        ids = np.asarray(tok.encode(text, bos=True))
        assert ids.max() < first and ids.max() <= tok_lib.NUM_TEXT_IDS - 1
    tokens = actions.encode(rng.normal(0, 1, (500, 7)), V)
    assert tokens.min() >= first and tokens.max() <= last
    assert tok.decode([V - 1, V - 256]) == "<action_1><action_256>"
    with pytest.raises(ValueError, match="neither text"):
        tok.decode([300])


def test_vocab_must_leave_room_for_actions():
    assert tok_lib.MIN_VOCAB == 259 + 256
    ByteTokenizer(tok_lib.MIN_VOCAB)
    with pytest.raises(ConfigError, match="vocab_size must be >= 515"):
        ByteTokenizer(512)
    assert isinstance(tok_lib.load_tokenizer("byte", 32000), ByteTokenizer)


def test_hf_tokenizer_needs_the_package(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "tokenizers", None)  # import fails as if not installed
    with pytest.raises(ConfigError, match="pip install tokenizers"):
        tok_lib.load_tokenizer(str(tmp_path / "tokenizer.json"), 32000)


def test_hf_tokenizer_json(tmp_path):
    tokenizers = pytest.importorskip("tokenizers")
    vocab = {"<unk>": 0, "<s>": 1, "</s>": 2, "put": 3, "the": 4, "cup": 5}
    tk = tokenizers.Tokenizer(tokenizers.models.WordLevel(vocab, unk_token="<unk>"))
    tk.pre_tokenizer = tokenizers.pre_tokenizers.Whitespace()
    path = tmp_path / "tokenizer.json"
    tk.save(str(path))
    tok = tok_lib.load_tokenizer(str(tmp_path), 600)
    assert tok.encode("put the cup", bos=True) == [1, 3, 4, 5] and tok.bos_id == 1
    with pytest.raises(ConfigError, match="vocab_size"):
        tok_lib.load_tokenizer(str(path), 4)
    path.write_text("not json")
    with pytest.raises(ConfigError, match="not a valid tokenizer.json"):
        tok_lib.load_tokenizer(str(path), 600)


def test_hf_tokenizer_added_tokens_past_v_are_allowed_but_not_bos_or_eos_among_actions(tmp_path):
    """llava-hf adds <image> and <pad> right after LLaMA's text ids, past V: allowed (text never
    makes them unless it spells them out, which encode refuses). A LLaMA-3-like tokenizer, whose
    BOS/EOS follow its text ids, with V counted past them would put them among the actions: refused."""
    tokenizers = pytest.importorskip("tokenizers")
    words = {"<unk>": 0, **{f"w{i}": i for i in range(3, 300)}}
    for specials, v, ok in (({"<s>": 1, "</s>": 2}, 300, True),
                            ({"<|begin_of_text|>": 300, "<|end_of_text|>": 301}, 302, False)):
        tk = tokenizers.Tokenizer(tokenizers.models.WordLevel({**words, **specials}, unk_token="<unk>"))
        tk.pre_tokenizer = tokenizers.pre_tokenizers.Whitespace()
        tk.add_special_tokens(["<image>"] if ok else [])
        path = tmp_path / f"{ok}.json"
        tk.save(str(path))
        if ok:  # 301 ids with <image>, V = 300: loads; text ids among the actions are still refused
            tok = tok_lib.load_tokenizer(str(path), v)
            assert tok.encode("w3 w4", bos=True) == [1, 3, 4]
            with pytest.raises(DataError, match="tokenizes to action ids"):
                tok.encode("w1 w299")
        else:
            with pytest.raises(ConfigError, match="BOS and EOS fall among the action ids 46..301"):
                tok_lib.load_tokenizer(str(path), v)


# ---------------------------------------------------------------------------------------------
# Prompt


def test_prompt_text_is_design_md():
    assert _squash(prompt_lib.render()) == _squash(DESIGN_PROMPT)
    if os.path.isfile(DESIGN_MD):  # and the copy above is still what DESIGN.md says
        with open(DESIGN_MD) as f:
            design = f.read()
        block = design.split("### The verifier's prompt")[1].split("```")[1]
        assert _squash(block) == _squash(DESIGN_PROMPT)


def test_clean_instruction():
    assert prompt_lib.clean_instruction("  Put the  Eggplant\nin the basket. ") == "put the eggplant in the basket"
    assert prompt_lib.clean_instruction("") == ""
    assert "attempting to put the cup on the plate. What" in prompt_lib.render("Put the cup on the plate.")


def test_prompt_batch_layout():
    tok = ByteTokenizer(V)
    builder = prompt_lib.PromptBuilder(tok, pad_multiple=16)
    texts = ["open the drawer", "put the spoon on the towel next to the pot"]
    batch = builder(np.asarray(texts, dtype=object))
    g, p = batch.prefix_ids.shape
    assert g == 2 and batch.prefix_mask.shape == (g, p) and batch.prefix_ids.dtype == np.int32
    b = batch.image_index
    assert b == 1 + len("USER: ") and (p - b) % 16 == 0
    assert tok.decode(batch.prefix_ids[0, :b]) == "USER: " and batch.prefix_ids[0, 0] == tok.bos_id
    assert batch.prefix_mask[:, :b].all()
    lengths = batch.prefix_mask.sum(1)
    assert lengths[0] < lengths[1]
    for row, text in enumerate(texts):
        m = batch.prefix_mask[row]
        # padding sits right after the image slot, then one contiguous run of text
        assert not m[b:b + (p - lengths[row])].any() and m[p - (lengths[row] - b):].all()
        tail = tok.decode(batch.prefix_ids[row, b:][m[b:]])
        assert tail == prompt_lib.AFTER_IMAGE.format(instruction=text)
    assert tok.decode(batch.suffix_ids) == prompt_lib.SUFFIX
    # the whole of one candidate, read back
    action = actions.encode(np.zeros(7), V)
    ids = prompt_lib.full_sequence_ids(batch, 0, action, image_id=tok_lib.EOS_ID)
    read = tok.decode(ids[:b]) + "<image>" + tok.decode(ids[b + 1:])
    expect = prompt_lib.render(texts[0]).replace("[7 action tokens]", tok.decode(action))
    assert read == expect


def test_prompt_fixed_length():
    tok = ByteTokenizer(V)
    batch = prompt_lib.PromptBuilder(tok, text_len=300)(["a", "b c"])
    assert batch.prefix_ids.shape == (2, batch.image_index + 300)
    with pytest.raises(DataError, match="raise text_len"):
        prompt_lib.PromptBuilder(tok, text_len=100)(["a"])
    with pytest.raises(DataError):
        prompt_lib.PromptBuilder(tok)([])
