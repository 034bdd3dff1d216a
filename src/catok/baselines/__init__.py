"""Every tokenizer behind one interface: BIN, FAST, OAT, CATok and its Table-3 ablations.

    from catok.baselines import make_tokenizer, load_tokenizer
    tok = make_tokenizer("fast", horizon=20, action_dim=4).fit(train_chunks)
    ids = tok.encode(chunks)                      # list of int64 arrays (variable length)
    actions, valid = tok.decode_with_validity(ids, mode="strict")
    tok.save_pretrained("fast-tok"); tok = load_tokenizer("fast-tok")

The concrete classes live in ``bin``, ``fast``, ``oat`` and ``catok_adapter``; they are imported on
first use, so FAST needs ``tokenizers`` and OAT ``vector-quantize-pytorch`` only when used.
"""

from .protocol import (
    DECODE_MODES,
    TOKENIZERS,
    ActionTokenizer,
    DecodeOutput,
    load_tokenizer,
    make_tokenizer,
    tokenizer_class,
)

__all__ = ["DECODE_MODES", "TOKENIZERS", "ActionTokenizer", "DecodeOutput", "load_tokenizer", 
           "make_tokenizer", "tokenizer_class"]
