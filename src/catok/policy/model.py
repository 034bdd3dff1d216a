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
* Generation (``policy.generation``): only the action ids (plus EOS for variable length) can be
  generated, exactly K new tokens for fixed length, greedy by default, with the KV cache; then
  detokenization (CATok with one flow step). The default lean path runs one prefill forward and a
  hand-written loop that computes logits for the allowed ids only; ``lean=False`` (or
  ``VLAPolicy.lean_generation = False``) uses ``backbone.generate`` with a logits processor, the
  reference it is tested against.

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

Modules: ``config`` (``PolicyConfig``, backbone presets, transformers config dicts), ``text`` (the
prompt template and the BPE), ``ids`` (the action-id layout, the frozen tokenizer), ``network``
(``VLAModel``), ``generation`` (constrained generation), ``folder`` (the policy folder); this module
puts them together as ``VLAPolicy``.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .._io import atomic_write_dir
from ..data.metaworld import DEFAULT_CAMERA
from ..interface import ActionTokenizer, Tokens
from .config import BACKBONES, CONFIG_NAME, PolicyConfig, clean_spec, config_from_spec, resolve_spec
from .folder import read_policy_folder, write_policy_files
from .generation import ActionOutput, ActionRangeProcessor, generate_lm_ids, generate_lm_ids_lean
from .ids import check_tokenizer_matches, freeze_tokenizer, from_lm_ids, to_lm_ids, tokenizer_modules
from .network import VLAModel
from .text import PROMPT_PREFIX, PROMPT_SUFFIX, default_instructions, train_text_tokenizer
from .vision import (
    VisionEncoder,
    is_vision_language_config,
    resolve_vision,
    split_vision_language_model,
    vision_spec_from_tower,
)

__all__ = [
    "BACKBONES",
    "CONFIG_NAME",
    "ActionOutput",
    "ActionRangeProcessor",
    "PolicyConfig",
    "VLAModel",
    "VLAPolicy",
    "check_tokenizer_matches",
    "config_from_spec",
    "default_instructions",
    "freeze_tokenizer",
    "resolve_spec",
    "tokenizer_modules",
    "train_text_tokenizer",
]

logger = logging.getLogger(__name__)


class VLAPolicy:
    """Text tokenizer + id mapping + ``VLAModel`` + frozen action tokenizer.

    Build one with ``VLAPolicy.build(backbone, tokenizer, state_mean=..., state_std=...)`` or load
    one with ``VLAPolicy.from_pretrained(folder)``.

    ``lean_generation`` (default True): the generation path used when a call does not pass ``lean``
    -- the lean loop over the KV cache, or (False) ``backbone.generate``, the reference.
    """

    lean_generation: bool = True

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
        config = config.replace(backbone=clean_spec(spec))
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
        """Action-tokenizer ids -> (B, T) LM ids (``policy.ids.to_lm_ids``)."""
        return to_lm_ids(self.config, tokens)

    def from_lm_ids(self, lm_ids: torch.Tensor | np.ndarray) -> tuple[Tokens, np.ndarray]:
        """(B, T) LM ids -> (action-tokenizer ids, (B,) well-formed) (``policy.ids.from_lm_ids``)."""
        return from_lm_ids(self.config, lm_ids)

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
        lean: bool | None = None,
        seed: int | None = None,
    ) -> torch.Tensor:
        """Constrained generation -> (B, T) LM ids (only action ids, EOS and, after EOS, PAD).

        ``prefix_tokens`` (fixed-length tokenizers): stop after the first k of the K tokens.
        ``lean``: the lean path (True) or ``backbone.generate`` (False); None: ``lean_generation``.
        ``seed``: with ``do_sample``, draw from a generator seeded with it (global RNG untouched).
        """
        return self._generate(
            instructions, states, images, do_sample, temperature, prefix_tokens, lean, seed
        ).ids

    @torch.inference_mode()
    def _generate(self, instructions, states, images, do_sample, temperature, prefix_tokens, lean, seed):
        c, model = self.config, self.model
        lean = self.lean_generation if lean is None else bool(lean)
        if not lean or model.training:
            model.eval()  # a walk over every submodule, which the lean path skips when it is not needed
        n_new = c.max_new_tokens
        if prefix_tokens is not None:
            n_new = self._check_prefix(prefix_tokens)
        dev = self.device
        states = torch.as_tensor(np.asarray(states, np.float32)).reshape(len(instructions), c.state_dim)
        embeds = model.embed_prefix(
            self.encode_instructions(instructions).to(dev), states.to(dev), self.suffix_ids.to(dev), images
        )  # (B, P, W)
        if lean:
            gen = torch.Generator(dev).manual_seed(seed) if seed is not None else None
            out = generate_lm_ids_lean(
                model.backbone, c, embeds, n_new, do_sample=do_sample, temperature=temperature, generator=gen
            )
        else:
            with torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else [], enabled=seed is not None):
                if seed is not None:
                    torch.manual_seed(seed)
                out = generate_lm_ids(
                    model.backbone, c, embeds, n_new, do_sample=do_sample, temperature=temperature
                )
        return out._replace(ids=out.ids.cpu())  # (B, T'), T' <= max_new_tokens (new ids only)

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
        lean: bool | None = None,
        seed: int | None = None,
    ) -> ActionOutput:
        """Generate action tokens and detokenize them into (B, H, D) raw actions.

        ``valid`` is False where the generated sequence is not well formed (no EOS for FAST), the
        tokenizer cannot decode it (FAST strict: not H x D coefficients) or the actions are not finite;
        those rows hold the tokenizer's own fallback (zeros in normalized units) or garbage and the
        caller must replace them (``policy.rollout`` does, and counts them).

        ``prefix_tokens`` = k < K (ordered tokenizers: CATok, OAT): anytime decoding, only the first
        k tokens are generated and the chunk is decoded from them with the tail masked
        (``prefix_decode``), trading detail for latency with the same trained policy.
        ``lean``, ``seed``: as in ``generate_ids``. The output carries the latency breakdown
        (``prefill_s``, ``per_token_s``, ``new_tokens``, ``decode_s``).
        """
        t0 = time.perf_counter()
        gen = self._generate(instructions, states, images, do_sample, 1.0, prefix_tokens, lean, seed)
        lm_ids = gen.ids
        t1 = time.perf_counter()
        n_new = int(lm_ids.shape[1])
        timing = {
            "prefill_s": gen.prefill_done - t0,
            "per_token_s": (t1 - gen.prefill_done) / max(n_new, 1),
            "new_tokens": n_new,
        }
        if prefix_tokens is not None and prefix_tokens < self.config.num_action_tokens:
            full = torch.full(
                (lm_ids.shape[0], self.config.num_action_tokens), self.config.action_offset, dtype=torch.long
            )
            full[:, : lm_ids.shape[1]] = lm_ids  # the masked tail's ids are never read
            tokens, ok = self.from_lm_ids(full)
            actions = self.action_tokenizer.prefix_decode(tokens, prefix_tokens, num_steps=num_steps)
            actions = np.asarray(actions, np.float32)
            valid = ok & np.isfinite(actions).all(axis=(1, 2))
            return ActionOutput(
                actions, valid, tokens[:, :prefix_tokens], t1 - t0, time.perf_counter() - t1, **timing
            )
        tokens, ok = self.from_lm_ids(lm_ids)
        out = self.action_tokenizer.decode_with_validity(tokens, mode=mode, num_steps=num_steps)
        actions = np.asarray(out.actions, np.float32)
        valid = ok & np.asarray(out.valid, bool) & np.isfinite(actions).all(axis=(1, 2))
        return ActionOutput(actions, valid, tokens, t1 - t0, time.perf_counter() - t1, **timing)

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
        """Write the policy folder's files into the existing ``folder`` (``policy.folder``)."""
        write_policy_files(folder, self.config, self.model, self.text_tokenizer, self.action_tokenizer)

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        *,
        tokenizer: str | Path | ActionTokenizer | None = None,
        device: str | torch.device = "cpu",
    ) -> VLAPolicy:
        """Load a policy folder; ``tokenizer`` overrides its ``tokenizer/`` copy (checked to match)."""
        return cls(*read_policy_folder(path, tokenizer=tokenizer, device=device))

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
