"""A policy folder: ``config.json`` (``PolicyConfig``), ``model.safetensors`` (backbone + state
projection + state statistics [+ vision encoder]), ``text_tokenizer/`` and ``tokenizer/`` (a copy of
the action tokenizer), so it is self-contained.

``read_policy_folder`` refuses an action tokenizer whose vocabulary, horizon, action dim or token
count does not match the config, a text tokenizer larger than the id layout, and weights that do
not match the config.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..baselines import load_tokenizer
from ..interface import ActionTokenizer
from .config import ACTION_TOKENIZER_DIR, CONFIG_NAME, TEXT_TOKENIZER_DIR, WEIGHTS_NAME, PolicyConfig
from .ids import check_tokenizer_matches
from .network import VLAModel


def write_policy_files(
    folder: str | Path,
    config: PolicyConfig,
    model: nn.Module,
    text_tokenizer: Any,
    action_tokenizer: ActionTokenizer,
) -> None:
    """Write the files of a policy folder into the existing ``folder``."""
    from safetensors.torch import save_model

    folder = Path(folder)
    (folder / CONFIG_NAME).write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    save_model(model, str(folder / WEIGHTS_NAME), metadata={"format": "pt", "library": "catok"})
    text_tokenizer.save_pretrained(str(folder / TEXT_TOKENIZER_DIR))
    action_tokenizer.save_pretrained(folder / ACTION_TOKENIZER_DIR)


def read_policy_folder(
    path: str | Path,
    *,
    tokenizer: str | Path | ActionTokenizer | None = None,
    device: str | torch.device = "cpu",
) -> tuple[PolicyConfig, VLAModel, Any, ActionTokenizer]:
    """A policy folder -> (config, model on ``device``, text tokenizer, action tokenizer).

    ``tokenizer`` overrides the folder's ``tokenizer/`` copy (checked to match).
    """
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
    text_tok = PreTrainedTokenizerFast.from_pretrained(str(path / TEXT_TOKENIZER_DIR), local_files_only=True)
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
    return config, model.to(device), text_tok, action_tok
