"""catok: causal action tokenization for autoregressive VLA policies."""

from .config import CATokConfig, DecoderConfig, EncoderConfig, LossConfig, QuantizerConfig, TrainConfig
from .normalize import QuantileNormalizer
from .presets import PRESETS, get_preset
from .tokenizer import CATokTokenizer

__version__ = "0.1.0"


def __getattr__(name: str):
    """``catok.CATokProcessor`` on first use: importing it imports transformers, which takes seconds."""
    if name == "CATokProcessor":
        from .processor import CATokProcessor

        return CATokProcessor
    raise AttributeError(f"module 'catok' has no attribute {name!r}")


__all__ = [
    "CATokConfig",
    "CATokProcessor",
    "CATokTokenizer",
    "DecoderConfig",
    "EncoderConfig",
    "LossConfig",
    "PRESETS",
    "QuantileNormalizer",
    "QuantizerConfig",
    "TrainConfig",
    "get_preset",
    "__version__",
]
