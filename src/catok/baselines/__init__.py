"""The baseline tokenizers (BIN, FAST, OAT) and the registry of every tokenizer, CATok included.

    from catok.baselines import make_tokenizer, load_tokenizer
    tok = make_tokenizer("fast", horizon=20, action_dim=4).fit(train_chunks)
    ids = tok.encode(chunks)                      # list of int64 arrays (variable length)
    actions, valid = tok.decode_with_validity(ids, mode="strict")
    tok.save_pretrained("fast-tok"); tok = load_tokenizer("fast-tok")

All of them implement ``catok.interface.ActionTokenizer``. The classes live in ``bin``, ``fast``,
``oat`` and ``catok.tokenizer`` (``catok``, ``catok-b``, ``catok-c``, ``catok-d``); they are imported
on first use, so FAST needs ``tokenizers`` and OAT ``vector-quantize-pytorch`` only when used.
"""

from ..interface import DECODE_MODES, ActionTokenizer, DecodeOutput, UndecodableTokensError
from .registry import TOKENIZERS, load_tokenizer, make_tokenizer, tokenizer_class

__all__ = ["DECODE_MODES", "TOKENIZERS", "ActionTokenizer", "DecodeOutput", "UndecodableTokensError",
           "load_tokenizer", "make_tokenizer", "tokenizer_class"]
