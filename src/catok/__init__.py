"""catok: causal action tokenization for autoregressive VLA policies."""

from .config import CATokConfig, DecoderConfig, EncoderConfig, LossConfig, QuantizerConfig, TrainConfig
from .normalize import QuantileNormalizer
from .presets import PRESETS, get_preset
from .tokenizer import CATokTokenizer

__version__ = "0.1.0"

__all__ = [
    "CATokConfig",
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
