"""VLA-CATok: purely autoregressive policies on Hugging Face causal LMs over any action tokenizer.

    from catok.policy import VLAPolicy, build_training_set, train_policy, evaluate_policy
    policy = VLAPolicy.build("llama-tiny", tokenizer, state_mean=obs.mean(0), state_std=obs.std(0))
    train_policy(policy, build_training_set(policy, data), PolicyTrainConfig(steps=2000), "runs/pol")
    result = evaluate_policy(VLAPolicy.from_pretrained("runs/pol"), "mt10", episodes=5)

``model`` (``VLAPolicy``: text tokenizer, id mapping, state projection, constrained generation, put
together from ``config``, ``text``, ``ids``, ``network``, ``generation`` and ``folder``),
``train`` (teacher-forced training with a frozen tokenizer), ``rollout`` (Meta-World closed loop),
``vision`` (the optional image prefix: SigLIP tower + projector, PaliGemma folders),
``compare`` (the same run for every tokenizer), ``cli`` (``catok policy train|eval|compare``).
Names are imported on first use, so ``add_policy_parser`` does not import torch or transformers.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "add_policy_parser": "cli",
    "BACKBONES": "config",
    "ActionOutput": "generation",
    "PolicyConfig": "config",
    "VLAModel": "network",
    "VLAPolicy": "model",
    "VisionEncoder": "vision",
    "VISION_TOWERS": "vision",
    "evaluate_policy": "rollout",
    "measure_latency": "rollout",
    "PolicyTrainConfig": "train",
    "build_training_set": "train",
    "train_policy": "train",
    "run_compare": "compare",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
