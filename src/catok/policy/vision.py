"""The image part of a vision-language policy: a ``transformers`` vision tower + a linear projector.

This is PaliGemma's vision path (SigLIP -> linear projection into the LM's width, one embedding per
image patch, placed in the prefix before the text), written against transformers' own modules so a
pretrained PaliGemma drops in:

* **random tiny towers** (tests, the CPU benchmark): ``AutoModel.from_config`` of a
  ``siglip_vision_model`` config (:data:`VISION_TOWERS`), a fresh ``nn.Linear`` projector;
* **a pretrained PaliGemma** (``PaliGemmaForConditionalGeneration`` folder on disk, on a GPU):
  :func:`split_vision_language_model` takes its ``vision_tower`` and ``multi_modal_projector.linear``
  as they are and its ``language_model`` + ``lm_head`` as a causal LM (``AutoModelForCausalLM`` of
  the text config), so the rest of the policy (id layout, ``generate`` with the KV cache, the
  constrained logits) is the text-only code path. The image features are exactly
  ``model.get_image_features(pixel_values).pooler_output`` (a test checks it).

The vision spec (``PolicyConfig.vision``) is a JSON dict: ``tower`` (the transformers config dict of
the tower, ``model_type`` included), ``image_size`` (the tower's input size), ``mean`` / ``std``
(per-channel pixel normalization, SigLIP's 0.5 / 0.5), ``render_size`` and ``camera`` (the images the
policy was trained on, rendered the same way in closed loop).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..data.metaworld import DEFAULT_CAMERA
from .config import clean_spec, config_from_spec, resolve_spec

# Vision towers: architecture only (a random SigLIP vision transformer built from its config).
VISION_TOWERS: dict[str, dict[str, Any]] = {
    "siglip-tiny": {
        "model_type": "siglip_vision_model",
        "hidden_size": 64,
        "intermediate_size": 128,
        "num_hidden_layers": 2,
        "num_attention_heads": 2,
        "image_size": 32,
        "patch_size": 8,
        "num_channels": 3,
        "vision_use_head": False,
    },
    "siglip-test": {
        "model_type": "siglip_vision_model",
        "hidden_size": 16,
        "intermediate_size": 32,
        "num_hidden_layers": 1,
        "num_attention_heads": 2,
        "image_size": 16,
        "patch_size": 8,
        "num_channels": 3,
        "vision_use_head": False,
    },
}
SIGLIP_MEAN = (0.5, 0.5, 0.5)
SIGLIP_STD = (0.5, 0.5, 0.5)


def resolve_vision(
    vision: str | dict | Path, *, render_size: int | None = None, camera: str = DEFAULT_CAMERA
) -> dict[str, Any]:
    """A vision spec from a :data:`VISION_TOWERS` name, a tower config dict or a JSON file of one."""
    if isinstance(vision, dict) and "tower" in vision:
        return copy.deepcopy(vision)
    tower = resolve_spec(vision, VISION_TOWERS, "vision tower")
    if "image_size" not in tower:
        raise ValueError(f"vision tower config {tower} has no 'image_size'")
    size = int(tower["image_size"])
    return {
        "tower": tower,
        "image_size": size,
        "mean": list(SIGLIP_MEAN),
        "std": list(SIGLIP_STD),
        "render_size": int(render_size or size),
        "camera": camera,
    }


class VisionEncoder(nn.Module):
    """uint8 images (B, h, w, 3) -> (B, N, W) prefix embeddings: tower patches through ``proj``.

    Args:
        spec: the vision spec (see the module docstring).
        width: the LM's embedding width W.
        tower, proj: existing modules (a pretrained PaliGemma's), else built from ``spec``.
    """

    def __init__(
        self, spec: dict[str, Any], width: int, tower: nn.Module | None = None, proj: nn.Linear | None = None
    ) -> None:
        super().__init__()
        from transformers import AutoModel

        self.spec = spec
        self.tower = tower if tower is not None else AutoModel.from_config(config_from_spec(spec["tower"]))
        hidden = self.tower.config.hidden_size
        self.proj = proj if proj is not None else nn.Linear(hidden, width)
        if self.proj.in_features != hidden or self.proj.out_features != width:
            raise ValueError(
                f"vision projector maps {self.proj.in_features} -> {self.proj.out_features}, expected "
                f"{hidden} (tower) -> {width} (LM width)"
            )
        self.register_buffer("mean", torch.tensor(spec["mean"], dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(spec["std"], dtype=torch.float32).view(1, 3, 1, 1))

    def pixel_values(self, images: torch.Tensor | np.ndarray) -> torch.Tensor:
        """uint8 (B, h, w, 3) -> normalized float (B, 3, S, S) at the tower's input size S."""
        x = torch.as_tensor(np.asarray(images)) if not torch.is_tensor(images) else images
        if x.ndim != 4 or x.shape[-1] != 3:
            raise ValueError(f"images must be (B, h, w, 3) RGB, got shape {tuple(x.shape)}")
        if x.dtype != torch.uint8:
            raise ValueError(f"images must be uint8 RGB (0-255), got dtype {x.dtype}")
        x = x.to(self.mean.device).permute(0, 3, 1, 2).float() / 255.0  # (B, 3, h, w)
        size = int(self.spec["image_size"])
        if x.shape[-2:] != (size, size):
            x = nn.functional.interpolate(x, size=(size, size), mode="bilinear", antialias=True)
        return (x - self.mean) / self.std

    def forward(self, images: torch.Tensor | np.ndarray) -> torch.Tensor:
        px = self.pixel_values(images).to(self.proj.weight.dtype)
        return self.proj(self.tower(pixel_values=px).last_hidden_state)  # (B, N, W)

    @torch.no_grad()
    def count_tokens(self) -> int:
        """Image embeddings per image N (one dummy forward)."""
        s = int(self.spec["render_size"])
        return int(self.forward(torch.zeros(1, s, s, 3, dtype=torch.uint8)).shape[1])


def is_vision_language_config(config: dict[str, Any]) -> bool:
    return "vision_config" in config and "text_config" in config


def split_vision_language_model(vlm: nn.Module) -> tuple[nn.Module, nn.Module, nn.Linear]:
    """A PaliGemma-style VLM -> (causal LM sharing its language model and lm_head, tower, projector).

    Works for models with ``model.vision_tower``, ``model.multi_modal_projector.linear``,
    ``model.language_model`` and ``lm_head`` (``PaliGemmaForConditionalGeneration``); no weight is
    copied. Other VLM layouts (Qwen-VL's patch merger and 3-D rotary positions) are refused.
    """
    from transformers import AutoModelForCausalLM

    inner = getattr(vlm, "model", None)
    parts = [getattr(inner, n, None) for n in ("vision_tower", "multi_modal_projector", "language_model")]
    head = getattr(vlm, "lm_head", None)
    linear = getattr(parts[1], "linear", None)
    if any(p is None for p in parts) or head is None or not isinstance(linear, nn.Linear):
        raise ValueError(
            f"{type(vlm).__name__} is not a PaliGemma-style vision-language model (vision_tower + "
            f"linear multi_modal_projector + language_model + lm_head); supported: PaliGemma"
        )
    lm = AutoModelForCausalLM.from_config(vlm.config.text_config)
    lm.model = parts[2]
    lm.lm_head = head
    return lm, parts[0], linear


def vision_spec_from_tower(tower: nn.Module, render_size: int | None, camera: str) -> dict[str, Any]:
    """The vision spec of an existing (pretrained) tower."""
    return resolve_vision(clean_spec(tower.config.to_dict()), render_size=render_size, camera=camera)
