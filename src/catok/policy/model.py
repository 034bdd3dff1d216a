"""VLA-CATok: a purely autoregressive policy on a Hugging Face causal LM, with any action tokenizer.

Sequence layout (one row per sample; axes: B batch, P prefix length, T suffix length, W width,
K action tokens, H horizon, D action dims, S state dims):

    [image embeddings x N, if configured]
    [PAD.. "Task: <instruction>, State:"] [state embedding x num_state_tokens] [";\\nAction:"]
    [a_1 .. a_K]                       (fixed-length tokenizers: exactly K action ids)
    [a_1 .. a_n EOS PAD ..]            (variable-length tokenizers, FAST: EOS-terminated)

* Text: a small byte-level BPE trained offline (``tokenizers``) on the Meta-World task descriptions
  and the template words, wrapped in ``PreTrainedTokenizerFast`` and saved in the policy folder.
  Byte level, so any instruction can be tokenized (unseen words fall back to bytes). The text part
  is left-padded with PAD to a fixed ``max_text_tokens``, so every prefix has the same length P and
  no attention mask or position-id bookkeeping is needed (PAD is an ordinary learned embedding).
* State: the 39-D observation, standardized with the training mean/std (clipped to +-5), through a
  learned linear projection to ``num_state_tokens`` embeddings. openpi writes the state as
  discretized text (one token per dim, 39 here); one projected embedding carries the same
  information in a sequence 38 tokens shorter, which matters most on a CPU.
* Action ids: a reserved range at the end of the LM vocabulary, as FAST/openpi map onto the
  vocabulary tail: LM id = ``action_offset + a`` with ``action_offset = text_vocab_size``; then EOS
  and PAD. ``lm_vocab_size = text_vocab_size + action_vocab_size + 2``.
* The action tokenizer is frozen: it only encodes training labels (precomputed once, under no_grad,
  ``policy.train.build_training_set``) and decodes generated ids; its parameters are never in the
  optimizer and have ``requires_grad=False`` (knowledge insulation by construction).
* Generation: ``backbone.generate(inputs_embeds=...)`` with a logits processor that keeps only the
  action ids (plus EOS for variable length), exactly K new tokens for fixed length, greedy by
  default, with the KV cache; then detokenization (CATok with one flow step).

A policy folder: ``config.json`` (``PolicyConfig``), ``model.safetensors`` (backbone + state
projection + state statistics), ``text_tokenizer/`` and ``tokenizer/`` (a copy of the action
tokenizer), so it is self-contained; ``VLAPolicy.from_pretrained`` refuses a tokenizer whose
vocabulary, horizon, action dim or token count does not match the config.

Pretrained backbones: pass a local model folder as ``backbone`` (``AutoModelForCausalLM``; on a GPU
e.g. a Qwen2.5 or Gemma checkpoint already on disk): its own text tokenizer is used and the action
ids are appended after its vocabulary (``resize_token_embeddings``).

Images (``policy.vision``): with ``vision=`` a vision tower (a transformers SigLIP vision model) and
a linear projector put one embedding per image patch at the head of the prefix, as PaliGemma does;
a local PaliGemma folder as ``backbone`` is split into its own tower, projector and language model
(``policy.vision.split_vision_language_model``), so the same code fine-tunes a pretrained PaliGemma.
The images are the ones the data carry (``EpisodeData.images``), rendered the same way in closed
loop (``PolicyConfig.vision["render_size"]`` / ``["camera"]``).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from .._io import atomic_write_dir
from ..baselines.protocol import ActionTokenizer, Tokens, load_tokenizer
from ..data.metaworld import DEFAULT_CAMERA

logger = logging.getLogger(__name__)

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
TEXT_TOKENIZER_DIR = "text_tokenizer"
ACTION_TOKENIZER_DIR = "tokenizer"
PROMPT_PREFIX = "Task: {instruction}, State:"
PROMPT_SUFFIX = ";\nAction:"
STATE_CLIP = 5.0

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


# ---- text tokenizer ------------------------------------------------------------------------------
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


# ---- the module Accelerate/DDP wraps ------------------------------------------------------------
def config_from_spec(spec: dict[str, Any]):
    """A transformers config object from its JSON dict (``model_type`` included)."""
    from transformers import AutoConfig

    spec = dict(spec)
    return AutoConfig.for_model(spec.pop("model_type"), **spec)


class VLAModel(nn.Module):
    """Backbone + state projection (+ vision encoder); the embedding lookup happens in ``forward``
    (inside DDP).

    Args:
        config: the policy config.
        backbone: an existing causal LM (built from ``config.backbone`` with random weights if None).
        vision: an existing ``VisionEncoder`` (built from ``config.vision`` if None and configured).
    """

    def __init__(
        self, config: PolicyConfig, backbone: nn.Module | None = None, vision: nn.Module | None = None
    ) -> None:
        super().__init__()
        from transformers import AutoModelForCausalLM

        self.config = config
        self.backbone = (
            backbone
            if backbone is not None
            else AutoModelForCausalLM.from_config(config_from_spec(config.backbone))
        )
        width = self.backbone.get_input_embeddings().embedding_dim
        if self.backbone.get_input_embeddings().num_embeddings < config.lm_vocab_size:
            raise ValueError(
                f"backbone vocabulary {self.backbone.get_input_embeddings().num_embeddings} is "
                f"smaller than the id layout needs ({config.lm_vocab_size})"
            )
        self.state_proj = nn.Linear(config.state_dim, width * config.num_state_tokens)
        self.register_buffer("state_mean", torch.zeros(config.state_dim))
        self.register_buffer("state_std", torch.ones(config.state_dim))
        self.vision = None
        if config.vision is not None:
            from .vision import VisionEncoder

            self.vision = vision if vision is not None else VisionEncoder(config.vision, width)

    def embed_prefix(
        self,
        text_ids: torch.Tensor,
        state: torch.Tensor,
        suffix_ids: torch.Tensor,
        images: torch.Tensor | np.ndarray | None = None,
    ) -> torch.Tensor:
        """[images (B, h, w, 3) uint8], text (B, Lt), state (B, S), prompt suffix (Ls,) -> (B, P, W)."""
        emb = self.backbone.get_input_embeddings()
        b = text_ids.shape[0]
        s = ((state.float() - self.state_mean) / self.state_std).clamp(-STATE_CLIP, STATE_CLIP)
        s = self.state_proj(s).view(b, self.config.num_state_tokens, -1)  # (B, NS, W)
        mid = emb(suffix_ids.to(text_ids.device))[None].expand(b, -1, -1)  # (B, Ls, W)
        parts = [emb(text_ids), s.to(mid.dtype), mid]
        if self.vision is not None:
            if images is None:
                raise ValueError(
                    "this policy has a vision tower: pass images, uint8 (B, h, w, 3), with the states"
                )
            if len(images) != b:
                raise ValueError(f"{len(images)} images for {b} states")
            parts.insert(0, self.vision(images).to(mid.dtype))  # (B, N, W)
        elif images is not None:
            raise ValueError("this policy is state-only (no vision tower) but images were passed")
        return torch.cat(parts, dim=1)  # (B, P, W)

    def forward(
        self,
        text_ids: torch.Tensor,
        state: torch.Tensor,
        suffix_ids: torch.Tensor,
        targets: torch.Tensor,
        images: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Teacher-forced cross-entropy on the action tokens (+EOS) only.

        Args:
            targets: (B, T) LM ids of the action suffix; PAD positions carry no loss.
        Returns:
            the mean loss over the non-PAD target tokens.
        """
        prefix = self.embed_prefix(text_ids, state, suffix_ids, images)  # (B, P, W)
        inputs = torch.cat([prefix, self.backbone.get_input_embeddings()(targets[:, :-1])], dim=1)
        t = targets.shape[1]
        logits = self.backbone(inputs_embeds=inputs, use_cache=False, logits_to_keep=t).logits  # (B, T, V)
        labels = targets.masked_fill(targets == self.config.pad_id, -100)
        return nn.functional.cross_entropy(
            logits.float().reshape(-1, logits.shape[-1]), labels.reshape(-1), ignore_index=-100
        )


class ActionRangeProcessor:
    """A ``LogitsProcessor``: every id outside the action range (and EOS when allowed) gets -inf."""

    def __init__(self, config: PolicyConfig) -> None:
        allowed = torch.zeros(config.lm_vocab_size, dtype=torch.bool)
        allowed[config.action_offset : config.action_offset + config.action_vocab_size] = True
        if not config.fixed_length:
            allowed[config.eos_id] = True
        self.allowed = allowed

    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor) -> torch.FloatTensor:
        allowed = self.allowed.to(scores.device)
        if scores.shape[-1] > allowed.shape[0]:  # a backbone with padded embedding rows
            allowed = torch.cat([allowed, allowed.new_zeros(scores.shape[-1] - allowed.shape[0])])
        return scores.masked_fill(~allowed[: scores.shape[-1]], float("-inf"))


class ActionOutput(NamedTuple):
    """``actions`` (B, H, D) raw units; ``valid`` (B,) decodable and finite; ``tokens`` the action ids
    (int64 (B, K), or a list of B arrays for variable length); ``generate_s``/``decode_s`` wall time."""

    actions: np.ndarray
    valid: np.ndarray
    tokens: Tokens
    generate_s: float
    decode_s: float


def tokenizer_modules(tok: ActionTokenizer) -> list[nn.Module]:
    """The torch modules inside an action tokenizer (none for BIN/FAST)."""
    found: list[nn.Module] = []
    for value in vars(tok).values():
        if isinstance(value, nn.Module):
            found.append(value)
        elif isinstance(getattr(value, "model", None), nn.Module):
            found.append(value.model)
    return found


def freeze_tokenizer(tok: ActionTokenizer) -> ActionTokenizer:
    """eval(), requires_grad=False and no leftover .grad on every parameter of the tokenizer (in place)."""
    for m in tokenizer_modules(tok):
        m.eval()
        m.requires_grad_(False)
        for p in m.parameters():
            p.grad = None
    return tok


def check_tokenizer_matches(config: PolicyConfig, tok: ActionTokenizer, where: str = "the policy") -> None:
    """Refuse an action tokenizer whose layout differs from ``config`` (ValueError naming each field)."""
    expected = {
        "tokenizer name": config.tokenizer_name,
        "vocab_size": config.action_vocab_size,
        "horizon": config.horizon,
        "action_dim": config.action_dim,
        "num_tokens": config.num_action_tokens,
        "fixed_length": config.fixed_length,
    }
    got = {
        "tokenizer name": tok.name,
        "vocab_size": tok.vocab_size,
        "horizon": tok.horizon,
        "action_dim": tok.action_dim,
        "num_tokens": tok.num_tokens,
        "fixed_length": tok.fixed_length,
    }
    bad = [
        f"{k}: policy expects {expected[k]!r}, tokenizer has {got[k]!r}"
        for k in expected
        if expected[k] != got[k]
    ]
    if bad:
        raise ValueError(f"the action tokenizer does not match {where}: " + "; ".join(bad))


class VLAPolicy:
    """Text tokenizer + id mapping + ``VLAModel`` + frozen action tokenizer.

    Build one with ``VLAPolicy.build(backbone, tokenizer, state_mean=..., state_std=...)`` or load
    one with ``VLAPolicy.from_pretrained(folder)``.
    """

    def __init__(
        self, config: PolicyConfig, model: VLAModel, text_tokenizer, action_tokenizer: ActionTokenizer
    ):
        check_tokenizer_matches(config, action_tokenizer)
        self.config = config
        self.model = model
        self.text_tokenizer = text_tokenizer
        self.action_tokenizer = freeze_tokenizer(action_tokenizer)
        self._text_cache: dict[str, list[int]] = {}
        self.suffix_ids = torch.tensor(self._text(PROMPT_SUFFIX), dtype=torch.long)  # (Ls,)

    # ---- construction --------------------------------------------------------------------------
    @classmethod
    def build(
        cls,
        backbone: str | dict | Path,
        action_tokenizer: ActionTokenizer,
        *,
        instructions: Sequence[str] | None = None,
        state_mean: np.ndarray | None = None,
        state_std: np.ndarray | None = None,
        state_dim: int = 39,
        n_execute: int = 10,
        num_state_tokens: int = 1,
        text_vocab_size: int = 512,
        seed: int = 0,
        vision: str | dict | Path | None = None,
        image_size: int | None = None,
        camera: str = DEFAULT_CAMERA,
    ) -> VLAPolicy:
        """A fresh policy (random backbone weights unless ``backbone`` is a local model folder).

        Args:
            backbone: a name in ``BACKBONES``, a transformers config dict (``model_type`` included),
                a path to such a JSON file, or a local pretrained model folder (a causal LM, or a
                PaliGemma vision-language model, whose vision tower is then used).
            vision: a vision tower for image input (a name in ``policy.vision.VISION_TOWERS``, a
                transformers vision config dict or JSON file); None: state only (unless ``backbone``
                is a vision-language model).
            image_size, camera: size and Meta-World camera of the images the data carry (rendered
                the same way in closed loop); the tower resizes them to its own input size.
            action_tokenizer: a fitted tokenizer; it is frozen here.
            instructions: texts the BPE text tokenizer is trained on (the 50 Meta-World task
                descriptions by default).
            state_mean, state_std: (S,) statistics of the training observations.
        """
        from transformers import AutoModelForCausalLM, AutoTokenizer

        from .vision import (
            is_vision_language_config,
            resolve_vision,
            split_vision_language_model,
            vision_spec_from_tower,
        )

        if action_tokenizer.normalizer is None:
            raise ValueError(f"the {action_tokenizer.name} tokenizer is not fitted")
        pretrained, encoder, vision_spec = None, None, None
        if vision is not None:
            vision_spec = resolve_vision(vision, render_size=image_size, camera=camera)
        if isinstance(backbone, str | Path) and Path(backbone).is_dir():
            text_tok = AutoTokenizer.from_pretrained(str(backbone), local_files_only=True)
            folder_config = json.loads((Path(backbone) / "config.json").read_text())
            if is_vision_language_config(folder_config):
                from transformers import AutoModelForImageTextToText

                from .vision import VisionEncoder

                if vision is not None:
                    raise ValueError(f"{backbone} is a vision-language model with its own vision tower")
                vlm = AutoModelForImageTextToText.from_pretrained(str(backbone), local_files_only=True)
                pretrained, tower, proj = split_vision_language_model(vlm)
                vision_spec = vision_spec_from_tower(tower, image_size, camera)
                encoder = VisionEncoder(vision_spec, proj.out_features, tower, proj)
            else:
                pretrained = AutoModelForCausalLM.from_pretrained(str(backbone), local_files_only=True)
            spec = pretrained.config.to_dict()
            # action ids go after every existing row (some checkpoints pad their embedding table)
            text_rows = max(len(text_tok), pretrained.get_input_embeddings().num_embeddings)
        else:
            spec = resolve_spec(backbone, BACKBONES, "backbone", " or a local model folder")
            text_tok = train_text_tokenizer(list(instructions or default_instructions()), text_vocab_size)
            text_rows = len(text_tok)
        texts = list(instructions or default_instructions())
        longest = max(
            len(text_tok.encode(PROMPT_PREFIX.format(instruction=t), add_special_tokens=False)) for t in texts
        )
        config = PolicyConfig(
            backbone={"model_type": spec["model_type"]},
            tokenizer_name=action_tokenizer.name,
            horizon=action_tokenizer.horizon,
            action_dim=action_tokenizer.action_dim,
            action_vocab_size=action_tokenizer.vocab_size,
            num_action_tokens=action_tokenizer.num_tokens,
            fixed_length=action_tokenizer.fixed_length,
            text_vocab_size=text_rows,
            max_text_tokens=longest + 4,
            state_dim=state_dim,
            num_state_tokens=num_state_tokens,
            n_execute=n_execute,
            vision=vision_spec,
        )
        spec = {
            **spec,
            "vocab_size": config.lm_vocab_size,
            "eos_token_id": config.eos_id,
            "pad_token_id": config.pad_id,
            "bos_token_id": None,
        }
        if pretrained is not None:
            pretrained.resize_token_embeddings(config.lm_vocab_size)
            spec = pretrained.config.to_dict()
        config = config.replace(backbone=_clean_spec(spec))
        torch.manual_seed(seed)
        model = VLAModel(config, pretrained, encoder)
        if state_mean is not None:
            model.state_mean.copy_(torch.as_tensor(np.asarray(state_mean, np.float32)))
        if state_std is not None:
            std = np.maximum(np.asarray(state_std, np.float32), 1e-3)
            model.state_std.copy_(torch.as_tensor(std))
        return cls(config, model, text_tok, action_tokenizer)

    # ---- id mapping ----------------------------------------------------------------------------
    def to_lm_ids(self, tokens: Tokens) -> torch.Tensor:
        """Action-tokenizer ids -> (B, T) LM ids: + action_offset; variable length gets EOS then PAD.

        T = K for fixed length, else max_new_tokens (= upper bound K + 1 for the EOS).
        """
        c = self.config
        if c.fixed_length:
            ids = torch.as_tensor(np.asarray(tokens), dtype=torch.long)
            if ids.ndim != 2 or ids.shape[1] != c.num_action_tokens:
                raise ValueError(
                    f"expected (B, {c.num_action_tokens}) action ids, got shape {tuple(ids.shape)}"
                )
            self._check_action_ids(ids)
            return ids + c.action_offset
        out = torch.full((len(tokens), c.max_new_tokens), c.pad_id, dtype=torch.long)
        for b, seq in enumerate(tokens):
            seq = torch.as_tensor(np.asarray(seq), dtype=torch.long).reshape(-1)
            if len(seq) > c.num_action_tokens:
                raise ValueError(
                    f"sequence {b} has {len(seq)} action ids, more than the bound {c.num_action_tokens}"
                )
            self._check_action_ids(seq)
            out[b, : len(seq)] = seq + c.action_offset
            out[b, len(seq)] = c.eos_id
        return out

    def from_lm_ids(self, lm_ids: torch.Tensor | np.ndarray) -> tuple[Tokens, np.ndarray]:
        """(B, T) LM ids -> (action-tokenizer ids, (B,) well-formed).

        Fixed length: (B, K) int64; a row that is not K action ids is not well-formed (its ids are
        clamped into range so the array stays decodable). Variable length: each row cut at its first
        EOS; a row without EOS, or with a non-action id before it, is not well-formed.
        """
        c = self.config
        ids = torch.as_tensor(np.asarray(lm_ids), dtype=torch.long)
        a = ids - c.action_offset
        in_range = (a >= 0) & (a < c.action_vocab_size)
        if c.fixed_length:
            ok = (in_range.all(dim=1) & torch.tensor(ids.shape[1] == c.num_action_tokens)).numpy()
            return a[:, : c.num_action_tokens].clamp(0, c.action_vocab_size - 1).numpy(), ok
        seqs, ok = [], np.zeros(ids.shape[0], bool)
        for b, row in enumerate(ids):
            eos = torch.nonzero(row == c.eos_id)
            end = int(eos[0]) if len(eos) else len(row)
            body = a[b, :end]
            good = bool(in_range[b, :end].all())
            ok[b] = good and len(eos) > 0
            seqs.append(body.numpy() if good else body[in_range[b, :end]].numpy())
        return seqs, ok

    def _check_action_ids(self, ids: torch.Tensor) -> None:
        if ids.numel() and (ids.min() < 0 or ids.max() >= self.config.action_vocab_size):
            raise ValueError(
                f"action ids must lie in [0, {self.config.action_vocab_size}), got "
                f"[{int(ids.min())}, {int(ids.max())}]"
            )

    # ---- text ----------------------------------------------------------------------------------
    def _text(self, text: str) -> list[int]:
        if text not in self._text_cache:
            self._text_cache[text] = list(self.text_tokenizer.encode(text, add_special_tokens=False))
        return self._text_cache[text]

    def encode_instructions(self, instructions: Sequence[str]) -> torch.Tensor:
        """Instructions -> (B, max_text_tokens) text ids, left-padded with PAD (truncated on the left)."""
        n = self.config.max_text_tokens
        out = torch.full((len(instructions), n), self.config.pad_id, dtype=torch.long)
        for b, text in enumerate(instructions):
            ids = self._text(PROMPT_PREFIX.format(instruction=text))
            if len(ids) > n:
                logger.warning("instruction %r is %d text tokens, truncated to %d", text, len(ids), n)
                ids = ids[-n:]
            out[b, n - len(ids) :] = torch.tensor(ids, dtype=torch.long)
        return out

    # ---- inference -----------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @torch.inference_mode()
    def generate_ids(
        self,
        instructions: Sequence[str],
        states: np.ndarray | torch.Tensor,
        images: np.ndarray | torch.Tensor | None = None,
        *,
        do_sample: bool = False,
        temperature: float = 1.0,
        prefix_tokens: int | None = None,
    ) -> torch.Tensor:
        """Constrained generation -> (B, T) LM ids (only action ids, EOS and, after EOS, PAD).

        ``prefix_tokens`` (fixed-length tokenizers): stop after the first k of the K tokens.
        """
        from transformers import GenerationConfig, LogitsProcessorList

        c, model = self.config, self.model.eval()
        n_new = c.max_new_tokens
        if prefix_tokens is not None:
            n_new = self._check_prefix(prefix_tokens)
        dev = self.device
        states = torch.as_tensor(np.asarray(states, np.float32)).reshape(len(instructions), c.state_dim)
        embeds = model.embed_prefix(
            self.encode_instructions(instructions).to(dev), states.to(dev), self.suffix_ids.to(dev), images
        )  # (B, P, W)
        gen = GenerationConfig(
            max_new_tokens=n_new,
            min_new_tokens=n_new if c.fixed_length else 1,
            do_sample=do_sample,
            temperature=temperature if do_sample else None,
            top_k=None,
            top_p=None,
            eos_token_id=None if c.fixed_length else c.eos_id,
            pad_token_id=c.pad_id,
            bos_token_id=None,
            use_cache=True,
        )
        mask = torch.ones(embeds.shape[:2], dtype=torch.long, device=dev)
        out = model.backbone.generate(
            inputs_embeds=embeds,
            attention_mask=mask,
            generation_config=gen,
            logits_processor=LogitsProcessorList([ActionRangeProcessor(c)]),
        )
        return out.cpu()  # (B, T'), T' <= max_new_tokens (new ids only)

    def generate_actions(
        self,
        instructions: Sequence[str],
        states: np.ndarray | torch.Tensor,
        images: np.ndarray | torch.Tensor | None = None,
        *,
        num_steps: int = 1,
        mode: str = "strict",
        do_sample: bool = False,
        prefix_tokens: int | None = None,
    ) -> ActionOutput:
        """Generate action tokens and detokenize them into (B, H, D) raw actions.

        ``valid`` is False where the generated sequence is not well formed (no EOS for FAST), the
        tokenizer cannot decode it (FAST strict: not H x D coefficients) or the actions are not finite;
        those rows hold the tokenizer's own fallback (zeros in normalized units) or garbage and the
        caller must replace them (``policy.rollout`` does, and counts them).

        ``prefix_tokens`` = k < K (ordered tokenizers: CATok, OAT): anytime decoding, only the first
        k tokens are generated and the chunk is decoded from them with the tail masked
        (``prefix_decode``), trading detail for latency with the same trained policy.
        """
        t0 = time.perf_counter()
        lm_ids = self.generate_ids(
            instructions, states, images, do_sample=do_sample, prefix_tokens=prefix_tokens
        )
        t1 = time.perf_counter()
        if prefix_tokens is not None and prefix_tokens < self.config.num_action_tokens:
            full = torch.full(
                (lm_ids.shape[0], self.config.num_action_tokens), self.config.action_offset, dtype=torch.long
            )
            full[:, : lm_ids.shape[1]] = lm_ids  # the masked tail's ids are never read
            tokens, ok = self.from_lm_ids(full)
            actions = self.action_tokenizer.prefix_decode(tokens, prefix_tokens, num_steps=num_steps)
            actions = np.asarray(actions, np.float32)
            valid = ok & np.isfinite(actions).all(axis=(1, 2))
            return ActionOutput(actions, valid, tokens[:, :prefix_tokens], t1 - t0, time.perf_counter() - t1)
        tokens, ok = self.from_lm_ids(lm_ids)
        out = self.action_tokenizer.decode_with_validity(tokens, mode=mode, num_steps=num_steps)
        actions = np.asarray(out.actions, np.float32)
        valid = ok & np.asarray(out.valid, bool) & np.isfinite(actions).all(axis=(1, 2))
        return ActionOutput(actions, valid, tokens, t1 - t0, time.perf_counter() - t1)

    def _check_prefix(self, k: int) -> int:
        c = self.config
        if not (c.fixed_length and getattr(self.action_tokenizer, "supports_prefix", False)):
            raise ValueError(
                f"prefix_tokens needs an ordered fixed-length tokenizer (catok, oat), not {c.tokenizer_name}"
            )
        if not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= c.num_action_tokens:
            raise ValueError(f"prefix_tokens must be an int in [1, {c.num_action_tokens}], got {k!r}")
        return k

    def fallback_chunk(self) -> np.ndarray:
        """(H, D) zeros in normalized units (the q01/q99 midpoint) in raw units."""
        norm = self.action_tokenizer.normalizer
        zeros = torch.zeros(self.config.horizon, self.config.action_dim)
        return norm.unnormalize(zeros).numpy().astype(np.float32)

    # ---- persistence ---------------------------------------------------------------------------
    def save_pretrained(self, path: str | Path) -> Path:
        """Write the self-contained policy folder atomically."""
        return atomic_write_dir(path, self.write_files)

    def write_files(self, folder: Path) -> None:
        from safetensors.torch import save_model

        folder = Path(folder)
        (folder / CONFIG_NAME).write_text(json.dumps(self.config.to_dict(), indent=2) + "\n")
        save_model(self.model, str(folder / WEIGHTS_NAME), metadata={"format": "pt", "library": "catok"})
        self.text_tokenizer.save_pretrained(str(folder / TEXT_TOKENIZER_DIR))
        self.action_tokenizer.save_pretrained(folder / ACTION_TOKENIZER_DIR)

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        *,
        tokenizer: str | Path | ActionTokenizer | None = None,
        device: str | torch.device = "cpu",
    ) -> VLAPolicy:
        """Load a policy folder; ``tokenizer`` overrides its ``tokenizer/`` copy (checked to match)."""
        from safetensors import SafetensorError
        from safetensors.torch import load_model
        from transformers import PreTrainedTokenizerFast

        path = Path(path)
        if not (path / CONFIG_NAME).is_file():
            raise FileNotFoundError(f"policy folder {str(path)!r} has no {CONFIG_NAME}")
        try:
            config = PolicyConfig.from_dict(json.loads((path / CONFIG_NAME).read_text()))
        except (json.JSONDecodeError, TypeError) as e:
            raise ValueError(f"{path / CONFIG_NAME} is not a valid policy config: {e}") from e
        if tokenizer is None or isinstance(tokenizer, str | Path):
            tok_path = Path(tokenizer) if tokenizer is not None else path / ACTION_TOKENIZER_DIR
            action_tok = load_tokenizer(tok_path)
        else:
            action_tok = tokenizer
        check_tokenizer_matches(config, action_tok, where=f"the policy in {path}")
        text_tok = PreTrainedTokenizerFast.from_pretrained(
            str(path / TEXT_TOKENIZER_DIR), local_files_only=True
        )
        if len(text_tok) > config.text_vocab_size:
            raise ValueError(
                f"{path / TEXT_TOKENIZER_DIR} has {len(text_tok)} ids, the config expects "
                f"{config.text_vocab_size}"
            )
        model = VLAModel(config)
        try:
            load_model(model, str(path / WEIGHTS_NAME), strict=True)
        except (SafetensorError, OSError, RuntimeError) as e:
            raise ValueError(f"{path / WEIGHTS_NAME} does not match {path / CONFIG_NAME}: {e}") from e
        return cls(config, model.to(device), text_tok, action_tok)

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.model.parameters() if p.requires_grad]

    def __repr__(self) -> str:
        n = sum(p.numel() for p in self.model.parameters())
        c = self.config
        vision = f", vision={c.vision['tower']['model_type']}" if c.vision else ""
        return (
            f"VLAPolicy(backbone={c.backbone['model_type']}{vision}, params={n / 1e6:.2f}M, "
            f"tokenizer={c.tokenizer_name}, "
            f"K={c.num_action_tokens}{'' if c.fixed_length else ' (max)'}, H={c.horizon}, "
            f"n_execute={c.n_execute}, lm_vocab={c.lm_vocab_size})"
        )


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


def _clean_spec(spec: dict[str, Any]) -> dict[str, Any]:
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
