"""Text tokenizers for the verifier, with the 7 action tokens on the last 256 ids of the vocabulary.

Two tokenizers share one small interface (`vocab_size`, `bos_id`, `eos_id`, `encode`, `decode`):

- `ByteTokenizer`, the one that ships with rmjax (nothing to download): LLaMA-compatible byte
  fallback. Its ids mean what they mean in LLaMA's SentencePiece vocabulary,

      0 <unk>   1 <s>   2 </s>   3 .. 258  the bytes <0x00> .. <0xFF>

  and text is encoded as its UTF-8 bytes, one id per byte (`3 + byte`). A LLaMA model reads the
  same text from these ids (byte fallback is part of its vocabulary), just in more tokens than its
  own merges would use. Text therefore only ever produces ids 0..258.
- `HFTokenizer`, a Hugging Face `tokenizer.json` (e.g. a LLaVA checkpoint's) through the optional
  `tokenizers` package.

Action tokens are `V - 256 .. V - 1` (`rmjax.actions.encode`, OpenVLA's convention), so a vocabulary
must be large enough that they never collide with text: `V >= 259 + 256` for the byte tokenizer. With
a real LLaMA vocabulary (V = 32000) the last 256 ids are rarely used word pieces that OpenVLA
repurposes; `HFTokenizer.encode` refuses text that would produce one, so an action id in a prompt
always means an action.
"""

from __future__ import annotations

import os
from typing import Protocol, Sequence

import numpy as np

from rmjax.actions import NUM_BINS
from rmjax.errors import ConfigError, DataError

UNK_ID, BOS_ID, EOS_ID = 0, 1, 2
BYTE_OFFSET = 3  # id of byte 0x00
NUM_TEXT_IDS = BYTE_OFFSET + 256  # ids 0..258 are all the byte tokenizer ever emits
MIN_VOCAB = NUM_TEXT_IDS + NUM_BINS  # 515: text ids and action ids must not overlap
BUILTIN = "byte"


class Tokenizer(Protocol):
    """What the prompt builder needs from a tokenizer."""

    vocab_size: int
    bos_id: int
    eos_id: int

    def encode(self, text: str, bos: bool = False) -> list[int]: ...

    def decode(self, ids: Sequence[int]) -> str: ...


def action_id_range(vocab_size: int) -> tuple[int, int]:
    """`(first, last)` action token ids, inclusive: the last 256 ids of the vocabulary."""
    return vocab_size - NUM_BINS, vocab_size - 1


class ByteTokenizer:
    """The built-in LLaMA-compatible byte-fallback tokenizer (see the module docstring)."""

    bos_id, eos_id, unk_id = BOS_ID, EOS_ID, UNK_ID

    def __init__(self, vocab_size: int):
        if not isinstance(vocab_size, (int, np.integer)) or int(vocab_size) < MIN_VOCAB:
            raise ConfigError(f"byte tokenizer: vocab_size must be >= {MIN_VOCAB} ({NUM_TEXT_IDS} text ids + "
                              f"{NUM_BINS} action ids), got {vocab_size!r}")
        self.vocab_size = int(vocab_size)

    def encode(self, text: str, bos: bool = False) -> list[int]:
        """UTF-8 bytes of `text` as ids `3 + byte`, after `<s>` when `bos`."""
        ids = [BYTE_OFFSET + b for b in text.encode("utf-8")]
        return [BOS_ID] + ids if bos else ids

    def decode(self, ids: Sequence[int]) -> str:
        """Inverse of `encode`. `<s>`, `</s>`, `<unk>` are dropped; action ids are shown as
        `<action_d>` with `d` their bin (1..256) so a printed prompt stays readable; any other id
        (unused by this tokenizer) is an error."""
        first_action = self.vocab_size - NUM_BINS
        out, pending = [], bytearray()
        for i in (int(x) for x in np.asarray(ids).reshape(-1)):
            if BYTE_OFFSET <= i < NUM_TEXT_IDS:
                pending.append(i - BYTE_OFFSET)
                continue
            out.append(pending.decode("utf-8", errors="replace"))
            pending = bytearray()
            if first_action <= i < self.vocab_size:
                out.append(f"<action_{self.vocab_size - i}>")
            elif i not in (UNK_ID, BOS_ID, EOS_ID):
                raise ValueError(f"byte tokenizer: id {i} is neither text (0..{NUM_TEXT_IDS - 1}) nor an "
                                 f"action ({first_action}..{self.vocab_size - 1})")
        out.append(pending.decode("utf-8", errors="replace"))
        return "".join(out)


class HFTokenizer:
    """A Hugging Face `tokenizer.json` (LLaMA / LLaVA style), via the optional `tokenizers` package.

    The prompt is encoded in pieces (text before the image, after it, after the actions), each
    without special tokens, as LLaVA's `tokenizer_image_token` does; whether a checkpoint's
    SentencePiece normalizer adds a leading "▁" to each piece is the checkpoint's own behaviour,
    kept as it is. `rmjax convert llava` copies a checkpoint's `tokenizer.json` into the run and
    points the config here; tests/test_convert_llava.py checks the ids equal transformers' fast
    tokenizer on the same file.
    """

    def __init__(self, path: str, vocab_size: int):
        try:
            import tokenizers  # optional dependency: only needed for pretrained checkpoints
        except ImportError as e:
            raise ConfigError("loading a tokenizer.json needs the 'tokenizers' package: "
                              "pip install tokenizers (or use the built-in tokenizer, 'byte')") from e
        if os.path.isdir(path):
            path = os.path.join(path, "tokenizer.json")
        if not os.path.isfile(path):
            raise ConfigError(f"tokenizer file {path!r} does not exist")
        try:
            self._tok = tokenizers.Tokenizer.from_file(path)
        except Exception as e:  # the Rust side raises a bare Exception for any parse error
            raise ConfigError(f"{path} is not a valid tokenizer.json ({e}); point model.tokenizer at the file "
                              f"from the checkpoint, or use 'byte'") from None
        self.vocab_size = int(vocab_size)
        # Its added tokens (llava-hf's <image> and <pad>, right after the text vocabulary) may lie past V:
        # text never tokenizes to them unless it spells them out, which `encode` refuses.
        n = self._tok.get_vocab_size(with_added_tokens=False)
        if n > self.vocab_size:
            raise ConfigError(f"{path}: the tokenizer has {n} text ids but the model's vocab_size is {self.vocab_size}")
        if self.vocab_size <= NUM_BINS:
            raise ConfigError(f"vocab_size must exceed the {NUM_BINS} action tokens, got {self.vocab_size}")
        self.bos_id = self._special(("<s>", "<|begin_of_text|>"), BOS_ID)
        self.eos_id = self._special(("</s>", "<|end_of_text|>"), EOS_ID)
        first_action = self.vocab_size - NUM_BINS
        clash = [name for name, i in (("BOS", self.bos_id), ("EOS", self.eos_id)) if first_action <= i < self.vocab_size]
        if clash:  # e.g. a LLaMA-3 tokenizer, whose special tokens follow its text ids, with V past them
            raise ConfigError(f"{path}: {' and '.join(clash)} fall among the action ids {first_action}.."
                              f"{self.vocab_size - 1}; set model.action_vocab to the text vocabulary's size")

    def _special(self, names, default):
        for name in names:
            i = self._tok.token_to_id(name)
            if i is not None:
                return int(i)
        return default

    def encode(self, text: str, bos: bool = False) -> list[int]:
        ids = self._tok.encode(text, add_special_tokens=False).ids
        first_action = self.vocab_size - NUM_BINS
        bad = sorted({i for i in ids if i >= first_action})
        if bad:
            raise DataError(f"text {text!r} tokenizes to action ids {bad[:5]} (>= {first_action}); "
                            f"an action id in the prompt must only ever mean an action", feature="instruction")
        return [self.bos_id] + list(ids) if bos else list(ids)

    def decode(self, ids: Sequence[int]) -> str:
        return self._tok.decode([int(i) for i in np.asarray(ids).reshape(-1)], skip_special_tokens=True)


def load_tokenizer(spec: str, vocab_size: int) -> Tokenizer:
    """`"byte"` -> the built-in `ByteTokenizer`; a path to `tokenizer.json` (or its folder) -> `HFTokenizer`."""
    if spec == BUILTIN:
        return ByteTokenizer(vocab_size)
    return HFTokenizer(spec, vocab_size)
