"""The architecture and id layout of a VLA policy, its backbone presets and the folder's file names.

Also the transformers config dicts the policy is built from: ``resolve_spec`` (a dict, a preset
name or a JSON file -> a config dict), ``config_from_spec`` (-> a transformers config object) and
``clean_spec`` (a config object's dict reduced to what rebuilds the architecture).
"""

from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
TEXT_TOKENIZER_DIR = "text_tokenizer"
ACTION_TOKENIZER_DIR = "tokenizer"

# Backbone presets: architecture only (the vocabulary size is set from the id layout).
BACKBONES: dict[str, dict[str, Any]] = {
    "llama-tiny": {
        "model_type": "llama",
        "hidden_size": 128,
        "num_hidden_layers": 4,
        "num_attention_heads": 4,
        "num_key_value_heads": 4,
        "intermediate_size": 256,
        "max_position_embeddings": 512,
        "tie_word_embeddings": False,
    },
    "qwen2-tiny": {
        "model_type": "qwen2",
        "hidden_size": 128,
        "num_hidden_layers": 4,
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "intermediate_size": 256,
        "max_position_embeddings": 512,
        "tie_word_embeddings": True,
    },
    "llama-test": {
        "model_type": "llama",
        "hidden_size": 32,
        "num_hidden_layers": 2,
        "num_attention_heads": 2,
        "num_key_value_heads": 2,
        "intermediate_size": 64,
        "max_position_embeddings": 512,
        "tie_word_embeddings": False,
    },
}


@dataclass(frozen=True)
class PolicyConfig:
    """Architecture and id layout of a VLA policy (no run settings).

    Attributes:
        backbone: the Hugging Face config dict of the causal LM (``model_type`` included).
        tokenizer_name: registry name of the action tokenizer (``bin``, ``fast``, ``oat``, ``catok``...).
        horizon, action_dim: H and D of the action chunks.
        action_vocab_size: ids of the action tokenizer lie in [0, action_vocab_size).
        num_action_tokens: K (fixed length) or the tokenizer's upper bound (variable length).
        fixed_length: True for fixed-length tokenizers (no EOS).
        text_vocab_size: text ids lie in [0, text_vocab_size); action ids start there.
        max_text_tokens: the text prefix is left-padded (or truncated) to this many ids.
        state_dim, num_state_tokens: S and the number of state embeddings.
        n_execute: actions executed per generated chunk (receding horizon), 1 <= n_execute <= H.
        vision: the vision spec (``policy.vision``) of the image prefix, or None (state only).
    """

    backbone: dict
    tokenizer_name: str
    horizon: int
    action_dim: int
    action_vocab_size: int
    num_action_tokens: int
    fixed_length: bool
    text_vocab_size: int
    max_text_tokens: int = 24
    state_dim: int = 39
    num_state_tokens: int = 1
    n_execute: int = 10
    vision: dict | None = None

    def __post_init__(self) -> None:
        for name in (
            "horizon",
            "action_dim",
            "action_vocab_size",
            "num_action_tokens",
            "text_vocab_size",
            "max_text_tokens",
            "state_dim",
            "num_state_tokens",
            "n_execute",
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"PolicyConfig.{name} must be a positive int, got {v!r}")
        if self.n_execute > self.horizon:
            raise ValueError(f"n_execute={self.n_execute} exceeds the horizon H={self.horizon}")
        if "model_type" not in self.backbone:
            raise ValueError("PolicyConfig.backbone must be a transformers config dict with a 'model_type'")
        if self.vision is not None:
            missing = {"tower", "image_size", "mean", "std", "render_size", "camera"} - set(self.vision)
            if missing:
                raise ValueError(f"PolicyConfig.vision lacks {sorted(missing)}")

    @property
    def action_offset(self) -> int:
        return self.text_vocab_size

    @property
    def eos_id(self) -> int:
        return self.text_vocab_size + self.action_vocab_size

    @property
    def pad_id(self) -> int:
        return self.eos_id + 1

    @property
    def lm_vocab_size(self) -> int:
        return self.pad_id + 1

    @property
    def max_new_tokens(self) -> int:
        return self.num_action_tokens if self.fixed_length else self.num_action_tokens + 1

    def replace(self, **changes: Any) -> PolicyConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"policy config has unknown fields {sorted(unknown)}; known: {sorted(known)}")
        return cls(**data)


def config_from_spec(spec: dict[str, Any]):
    """A transformers config object from its JSON dict (``model_type`` included)."""
    from transformers import AutoConfig

    spec = dict(spec)
    return AutoConfig.for_model(spec.pop("model_type"), **spec)


def resolve_spec(value: str | dict | Path, presets: dict[str, dict], kind: str, extra: str = "") -> dict:
    """A transformers config dict from a dict, a name in ``presets`` or a JSON file of one."""
    if isinstance(value, dict):
        spec = copy.deepcopy(value)
    elif str(value) in presets:
        spec = copy.deepcopy(presets[str(value)])
    elif Path(value).is_file():
        spec = json.loads(Path(value).read_text())
    else:
        raise ValueError(
            f"unknown {kind} {value!r}: expected one of {list(presets)}, a config dict, a config JSON "
            f"file{extra}"
        )
    if "model_type" not in spec:
        raise ValueError(f"{kind} config {spec} has no 'model_type'")
    return spec


def clean_spec(spec: dict[str, Any]) -> dict[str, Any]:
    """A transformers config dict reduced to what rebuilds the architecture (JSON-safe)."""
    drop = {
        "transformers_version",
        "architectures",
        "_name_or_path",
        "torch_dtype",
        "dtype",
        "id2label",
        "label2id",
        "output_attentions",
        "output_hidden_states",
        "return_dict",
    }
    return json.loads(json.dumps({k: v for k, v in spec.items() if k not in drop}, default=str))
