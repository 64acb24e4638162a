"""The verifier's prompt (RoboMonkey, Appendix B) as token ids, split where the candidates differ.

The full prompt, one line per turn:

    USER: <image> shows the current observation from the robot's wrist-mounted camera. The robot
    manipulation arm is attempting to [instruction]. What action should the robot take to
    effectively accomplish the task?
    ASSISTANT: The robot should take the action [7 action tokens]
    USER: Please evaluate the quality of the robot action.
    ASSISTANT: The quality score of the robot action is

(the first turn is one line; it is wrapped here). The reward is read from the last token.

Everything before the 7 action tokens depends only on the state (image + instruction): that is the
**prefix**, run once per group. Everything after them is the same text for every candidate of every
state: the **suffix**. Per candidate, the decoder then only runs `7 + S` tokens.

Token layout of one group's prefix, as `PromptBatch` holds it:

    prefix_ids [G, P] = [<s> "USER: "] [pad ... pad] [" shows ... take the action "]
                        `-- image_index --'  ^ the image tokens go here, before the padding

The image's tokens are spliced in at `image_index`, the same for every row (the text before the
image does not depend on the instruction), so the splice is a static slice. Instructions differ in
length, so the text after the image is left-padded to a common length; padding sits between the
image and that text and is masked (`prefix_mask` False). Position ids count only unmasked tokens, so
a padded row computes exactly what the same row would without padding.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Sequence

import jax
import numpy as np

from rmjax.actions import ACTION_DIM
from rmjax.errors import DataError
from rmjax.tokenizer import Tokenizer

IMAGE_PLACEHOLDER = "<image>"
ACTION_PLACEHOLDER = "[7 action tokens]"
INSTRUCTION_PLACEHOLDER = "[instruction]"

BEFORE_IMAGE = "USER: "
AFTER_IMAGE = (" shows the current observation from the robot's wrist-mounted camera. The robot manipulation "
               "arm is attempting to {instruction}. What action should the robot take to effectively "
               "accomplish the task?\nASSISTANT: The robot should take the action ")
SUFFIX = "\nUSER: Please evaluate the quality of the robot action.\nASSISTANT: The quality score of the robot action is"
PAD_ID = 0  # <unk>; masked out, so its value never matters


def clean_instruction(text: str) -> str:
    """Whitespace collapsed, stripped, lower-cased, without a final period (the prompt adds one).

    Bridge instructions vary in case and punctuation for the same task. An empty instruction stays
    empty: the prompt still reads "attempting to ." and the data pipeline decides whether such
    steps are kept.
    """
    text = re.sub(r"\s+", " ", str(text)).strip().lower()
    return text[:-1].rstrip() if text.endswith(".") else text


def render(instruction: str = INSTRUCTION_PLACEHOLDER) -> str:
    """The whole prompt as text, with `<image>` and `[7 action tokens]` placeholders (for humans and tests)."""
    if instruction != INSTRUCTION_PLACEHOLDER:
        instruction = clean_instruction(instruction)
    return BEFORE_IMAGE + IMAGE_PLACEHOLDER + AFTER_IMAGE.format(instruction=instruction) + ACTION_PLACEHOLDER + SUFFIX


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PromptBatch:
    """The prompt of G states, ready for `Verifier.__call__` (a pytree; `image_index` is static).

    prefix_ids   int32 [G, P]  text of the prefix without the image (layout in the module docstring)
    prefix_mask  bool  [G, P]  True for real tokens, False for padding
    suffix_ids   int32 [S]     text after the action tokens, shared by every candidate
    image_index  int           the image's N tokens go before `prefix_ids[:, image_index]`
    """

    prefix_ids: np.ndarray
    prefix_mask: np.ndarray
    suffix_ids: np.ndarray
    image_index: int = dataclasses.field(metadata=dict(static=True))

    @property
    def num_groups(self) -> int:
        return self.prefix_ids.shape[0]


class PromptBuilder:
    """Instructions -> `PromptBatch`, for one tokenizer.

    `text_len`: the length the text after the image is padded to. With None it is rounded up to a
    multiple of `pad_multiple`, so a training run sees few distinct shapes (each one compiles once).
    With a fixed `text_len`, an instruction that does not fit is an error, never silently cut.
    """

    def __init__(self, tokenizer: Tokenizer, *, text_len: int | None = None, pad_multiple: int = 32):
        self.tokenizer = tokenizer
        self.text_len = text_len
        self.pad_multiple = int(pad_multiple)
        self.head_ids = np.asarray([tokenizer.bos_id] + tokenizer.encode(BEFORE_IMAGE), np.int32)
        self.suffix_ids = np.asarray(tokenizer.encode(SUFFIX), np.int32)

    @property
    def image_index(self) -> int:
        return len(self.head_ids)

    def after_image_ids(self, instruction: str) -> list[int]:
        return self.tokenizer.encode(AFTER_IMAGE.format(instruction=clean_instruction(instruction)))

    def __call__(self, instructions: Sequence[str] | np.ndarray) -> PromptBatch:
        texts = [x.decode("utf-8") if isinstance(x, bytes) else str(x) for x in np.asarray(instructions).reshape(-1)]
        if not texts:
            raise DataError("a prompt batch needs at least one instruction")
        tails = [self.after_image_ids(t) for t in texts]
        longest = max(len(t) for t in tails)
        if self.text_len is None:
            width = -(-longest // self.pad_multiple) * self.pad_multiple
        else:
            width = self.text_len
            if longest > width:
                i = int(np.argmax([len(t) for t in tails]))
                raise DataError(f"instruction {texts[i]!r} makes a prompt of {longest} tokens after the image; "
                                f"text_len is {width} (raise text_len)", feature="instruction")
        g, b = len(texts), self.image_index
        ids = np.full((g, b + width), PAD_ID, np.int32)
        mask = np.zeros((g, b + width), bool)
        ids[:, :b], mask[:, :b] = self.head_ids, True
        for row, tail in enumerate(tails):
            ids[row, b + width - len(tail):] = tail
            mask[row, b + width - len(tail):] = True
        return PromptBatch(prefix_ids=ids, prefix_mask=mask, suffix_ids=self.suffix_ids.copy(), image_index=b)


def full_sequence_ids(prompt: PromptBatch, row: int, action_tokens: np.ndarray, image_id: int = -1) -> np.ndarray:
    """One candidate's whole prompt as ids without padding, the image as a single `image_id` marker:
    `[<s> "USER: "] [image_id] [" shows ... action "] [7 action ids] [suffix]`. For tests and for
    reading a prompt back (`tokenizer.decode`)."""
    action_tokens = np.asarray(action_tokens).reshape(-1)
    if action_tokens.shape != (ACTION_DIM,):
        raise ValueError(f"expected {ACTION_DIM} action tokens, got shape {action_tokens.shape}")
    ids, mask = np.asarray(prompt.prefix_ids[row]), np.asarray(prompt.prefix_mask[row])
    b = prompt.image_index
    return np.concatenate([ids[:b][mask[:b]], [image_id], ids[b:][mask[b:]], action_tokens,
                           np.asarray(prompt.suffix_ids)]).astype(np.int64)
