"""The text part of the prompt: its template and a small byte-level BPE trained offline.

The BPE (``tokenizers``) is trained on the Meta-World task descriptions and the template words and
wrapped in ``PreTrainedTokenizerFast`` (saved in the policy folder). Byte level, so any instruction
can be tokenized (unseen words fall back to bytes).
"""

from __future__ import annotations

from collections.abc import Sequence

PROMPT_PREFIX = "Task: {instruction}, State:"
PROMPT_SUFFIX = ";\nAction:"


def train_text_tokenizer(texts: Sequence[str], vocab_size: int = 512):
    """A byte-level BPE ``PreTrainedTokenizerFast`` trained offline on ``texts`` (+ the prompt template)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        min_frequency=1,
        show_progress=False,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        special_tokens=[],
    )
    corpus = [PROMPT_PREFIX.format(instruction=t) for t in texts] + [PROMPT_SUFFIX] * 4
    tok.train_from_iterator(sorted(set(corpus)), trainer=trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tok)


def default_instructions() -> list[str]:
    from ..data.metaworld import TASK_DESCRIPTIONS

    return list(TASK_DESCRIPTIONS.values())

