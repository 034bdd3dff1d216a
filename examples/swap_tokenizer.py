"""An action-tokenizer step of a VLA pipeline, end to end, with CATok or FAST swapped by one argument.

    python examples/swap_tokenizer.py --tokenizer catok --folder metaworld-mt10   # a folder or shipped name
    python examples/swap_tokenizer.py --tokenizer catok          # trains the tiny preset for a few seconds
    python examples/swap_tokenizer.py --tokenizer fast           # fits catok's FAST on the same data
    python examples/swap_tokenizer.py --tokenizer fast --folder path/to/fast   # the reference FAST processor

The steps are the ones a lerobot-style policy runs around its language model:

1. normalize: FAST expects actions already in [-1, 1], so they go through q01/q99 statistics of the
   training chunks first; a CATok processor folder carries its own statistics (``normalizer.json``)
   and takes raw units, so that step is the identity (``proc.normalizes_actions``);
2. tokenize through ``AutoProcessor.from_pretrained(folder, trust_remote_code=True)``: ``proc(chunks)``;
3. map the ids into the tail of a small random causal LM's vocabulary (a local ``LlamaConfig``,
   nothing downloaded), with the id layout of ``catok.policy.model.PolicyConfig``: action id a ->
   ``text_vocab_size + a``, then EOS and PAD;
4. teacher-force a few steps (cross-entropy on the action ids after a short prompt per chunk);
5. generate K ids (fixed length) or up to EOS (FAST), only action ids allowed
   (``catok.policy.model.ActionRangeProcessor``);
6. decode with ``proc.decode(ids, time_horizon=H, action_dim=D)``, undo step 1, and report tokens
   per chunk, undecodable chunks and the MAE against the true chunks (raw units).

A CATok sequence of K in-range ids always decodes. A FAST sequence decodes only if it spells exactly
H x D coefficients: catok's processors raise for the others (counted here as undecodable); the
reference FAST processor returns a zeros chunk instead, which cannot be told apart and is counted
as decodable.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

PROMPT_VOCAB = 32  # "text" ids of the prompt; action ids start after them


def chunks_of(data_spec: str, horizon: int, stride: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train chunks, held-out chunks), raw units (N, H, D), split by episode."""
    from catok.data import load_data
    from catok.data.episodes import ChunkDataset, split_episodes

    data = load_data(data_spec)
    train_eps, val_eps = split_episodes(data.num_episodes, 0.1, seed)
    train = ChunkDataset(data, train_eps, horizon, stride).chunks()
    val = ChunkDataset(data, val_eps, horizon, stride).chunks()
    return train.astype(np.float32), val.astype(np.float32)


def make_folder(kind: str, train: np.ndarray, out: Path, steps: int, seed: int) -> Path:
    """A processor folder made here when none is given: a briefly trained tiny CATok, or catok's FAST."""
    from catok.processor import CATokProcessor

    if kind == "fast":
        from catok.baselines import make_tokenizer

        tok = make_tokenizer("fast", train.shape[1], train.shape[2]).fit(train)
    else:
        from catok import CATokTokenizer, get_preset
        from catok.data.episodes import EpisodeData
        from catok.train import train as train_catok

        preset = get_preset("tiny")
        n, h, d = train.shape
        data = EpisodeData(
            actions=train.reshape(-1, d), episode_ends=np.arange(1, n + 1) * h, source="chunks"
        )
        cfg = preset.train.replace(
            steps=steps,
            stride=h,
            val_fraction=0.0,
            seed=seed,
            eval_every=steps,
            save_every=steps,
            warmup_steps=min(preset.train.warmup_steps, steps),
        )
        train_catok(data, preset.model.replace(horizon=h, action_dim=d), cfg, out / "run", progress=False)
        tok = CATokTokenizer.from_pretrained(out / "run")
    return CATokProcessor(tok).save_pretrained(out / kind, data="the example's training chunks")


class Normalize:
    """Step 1: q01/q99 -> [-1, 1] (clipped) unless the processor normalizes itself."""

    def __init__(self, proc, train: np.ndarray) -> None:
        self.identity = bool(getattr(proc, "normalizes_actions", False))
        flat = train.reshape(-1, train.shape[-1]).astype(np.float64)
        lo, hi = np.quantile(flat, [0.01, 0.99], axis=0)
        self.center, self.half = (hi + lo) / 2, np.maximum((hi - lo) / 2, 1e-6)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return x if self.identity else np.clip((x - self.center) / self.half, -1, 1).astype(np.float32)

    def inverse(self, x: np.ndarray) -> np.ndarray:
        return x if self.identity else (x * self.half + self.center).astype(np.float32)


def id_layout(proc, ids: list[list[int]], horizon: int, action_dim: int):
    """Step 3's layout: catok.policy's PolicyConfig (action ids after the prompt ids, then EOS, PAD)."""
    from catok.policy.model import PolicyConfig

    fixed = bool(getattr(proc, "fixed_length", False))
    bound = getattr(proc, "num_tokens", None) or 2 * max(len(s) for s in ids)  # reference FAST: no bound
    return PolicyConfig(
        backbone={"model_type": "llama"},
        tokenizer_name=str(getattr(proc, "name", "fast")),
        horizon=horizon,
        action_dim=action_dim,
        action_vocab_size=int(proc.vocab_size),
        num_action_tokens=int(bound),
        fixed_length=fixed,
        text_vocab_size=PROMPT_VOCAB,
        n_execute=1,
    )


def to_lm(cfg, ids: list[list[int]]) -> torch.Tensor:
    """Action ids -> (B, T) LM ids: + action_offset; variable length gets EOS, then PAD."""
    t = cfg.num_action_tokens if cfg.fixed_length else cfg.max_new_tokens
    out = torch.full((len(ids), t), cfg.pad_id, dtype=torch.long)
    for b, seq in enumerate(ids):
        seq = torch.as_tensor(seq, dtype=torch.long)[: cfg.num_action_tokens]
        out[b, : len(seq)] = seq + cfg.action_offset
        if not cfg.fixed_length:
            out[b, len(seq)] = cfg.eos_id
    return out


def from_lm(cfg, lm_ids: torch.Tensor) -> tuple[list[list[int]], np.ndarray]:
    """(B, T) generated LM ids -> (action ids per chunk, (B,) well formed: EOS present for FAST)."""
    seqs, ok = [], np.ones(len(lm_ids), bool)
    for b, row in enumerate(lm_ids.tolist()):
        if not cfg.fixed_length:
            ok[b] = cfg.eos_id in row
            row = row[: row.index(cfg.eos_id)] if ok[b] else row
        seqs.append([i - cfg.action_offset for i in row if cfg.action_offset <= i < cfg.eos_id])
    return seqs, ok


def prompts(n: int) -> torch.Tensor:
    """(n, 3) prompt ids that tell the chunks apart (base-PROMPT_VOCAB digits of the chunk index)."""
    i = torch.arange(n)
    return (
        torch.stack([i // PROMPT_VOCAB**2, (i // PROMPT_VOCAB) % PROMPT_VOCAB, i % PROMPT_VOCAB], dim=1)
        % PROMPT_VOCAB
    )


def run(args: argparse.Namespace) -> dict:
    from transformers import (
        AutoProcessor,
        GenerationConfig,
        LlamaConfig,
        LlamaForCausalLM,
        LogitsProcessorList,
    )

    from catok.policy.model import ActionRangeProcessor

    torch.manual_seed(args.seed)
    t0 = time.perf_counter()
    train, val = chunks_of(args.data, args.horizon, args.stride, args.seed)
    with tempfile.TemporaryDirectory(prefix="swap-tokenizer-") as tmp:
        if args.folder:
            from catok.pretrained import resolve

            folder = resolve(args.folder)  # a shipped name works too
        else:
            folder = make_folder(args.tokenizer, train, Path(tmp), args.train_steps, args.seed)
        proc = AutoProcessor.from_pretrained(str(folder), trust_remote_code=True)

        # 1-2. normalize and tokenize
        norm = Normalize(proc, train)
        rng = np.random.default_rng(args.seed)
        chunks = val[rng.choice(len(val), size=min(args.chunks, len(val)), replace=False)]  # (N, H, D) raw
        n, h, d = chunks.shape
        ids = proc(norm(chunks))  # list of N lists of ids
        lengths = np.array([len(s) for s in ids])

        # 3. ids into the tail of a random causal LM's vocabulary
        cfg = id_layout(proc, ids, h, d)
        lm = LlamaForCausalLM(
            LlamaConfig(
                vocab_size=cfg.lm_vocab_size,
                hidden_size=64,
                intermediate_size=128,
                num_hidden_layers=2,
                num_attention_heads=2,
                num_key_value_heads=2,
                max_position_embeddings=256,
                tie_word_embeddings=False,
                bos_token_id=None,
                eos_token_id=cfg.eos_id,
                pad_token_id=cfg.pad_id,
            )
        )
        prompt = prompts(n)  # (N, P)
        targets = to_lm(cfg, ids)  # (N, T)

        # 4. teacher forcing: the LM learns prompt -> action ids for these chunks
        opt = torch.optim.AdamW(lm.parameters(), lr=args.lr)
        inputs = torch.cat([prompt, targets], dim=1)  # (N, P + T)
        labels = inputs.masked_fill(inputs == cfg.pad_id, -100)
        labels[:, : prompt.shape[1]] = -100
        lm.train()
        losses = []
        for _ in range(args.steps):
            loss = lm(input_ids=inputs, labels=labels).loss
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        lm.eval()

        # 5. constrained generation: K ids, or until EOS
        gen = GenerationConfig(
            max_new_tokens=cfg.max_new_tokens,
            min_new_tokens=cfg.max_new_tokens if cfg.fixed_length else 1,
            do_sample=False,
            eos_token_id=None if cfg.fixed_length else cfg.eos_id,
            pad_token_id=cfg.pad_id,
            bos_token_id=None,
        )
        with torch.inference_mode():
            out = lm.generate(
                input_ids=prompt,
                attention_mask=torch.ones_like(prompt),
                generation_config=gen,
                logits_processor=LogitsProcessorList([ActionRangeProcessor(cfg)]),
            )
        generated, well_formed = from_lm(cfg, out[:, prompt.shape[1] :])

        # 6. decode; a chunk that does not decode is counted, never replaced by a made-up one
        pred = np.full((n, h, d), np.nan, np.float32)
        decodable = np.zeros(n, bool)
        for b, seq in enumerate(generated):
            if not well_formed[b] or not seq:
                continue
            try:
                pred[b] = norm.inverse(proc.decode([seq], time_horizon=h, action_dim=d))[0]
                decodable[b] = True
            except ValueError:
                pass
        round_trip = norm.inverse(proc.decode(ids, time_horizon=h, action_dim=d))  # the tokenizer alone
        matched = [
            np.mean(np.asarray(g[: len(t)]) == np.asarray(t[: len(g)])) if g else 0.0
            for g, t in zip(generated, ids, strict=True)
        ]
    return {
        "tokenizer": args.tokenizer,
        "processor": type(proc).__name__,
        "folder": str(args.folder or f"(made here: {args.tokenizer})"),
        "chunks": n,
        "horizon": h,
        "action_dim": d,
        "vocab_size": cfg.action_vocab_size,
        "fixed_length": cfg.fixed_length,
        "tokens_per_chunk": {
            "mean": float(lengths.mean()),
            "min": int(lengths.min()),
            "max": int(lengths.max()),
        },
        "generated_tokens_per_chunk": float(np.mean([len(s) for s in generated])),
        "teacher_forcing_loss": {"first": losses[0], "last": losses[-1]} if losses else None,
        "generated_ids_matching_targets": float(np.mean(matched)),
        "undecodable_chunks": int((~decodable).sum()),
        "mae_generated": float(np.abs(pred[decodable] - chunks[decodable]).mean())
        if decodable.any()
        else None,
        "mae_tokenizer_round_trip": float(np.abs(round_trip - chunks).mean()),
        "seconds": time.perf_counter() - t0,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tokenizer", choices=("catok", "fast"), default="catok")
    p.add_argument("--folder", help="a processor folder (or a shipped CATok name); default: make one here")
    p.add_argument("--data", default="metaworld-mt10", help="a catok data spec (default: the bundled MT10)")
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--stride", type=int, default=5)
    p.add_argument("--chunks", type=int, default=32, help="held-out chunks run through the pipeline")
    p.add_argument("--steps", type=int, default=40, help="teacher-forcing steps of the LM")
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--train-steps", type=int, default=100, help="tiny CATok training steps without --folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="also write the report here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    report = run(args)
    for key, value in report.items():
        print(f"{key:32s} {value}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
