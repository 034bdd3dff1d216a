"""Named presets: the paper's three settings (Appendix A) and CPU-sized ones.

The paper gives H, K, |C|, D', the optimizer and the batch size but not the width or depth of its
networks; the paper presets follow the authors' released configuration there: width 256, 8 encoder
and 8 decoder MMDiT blocks, 4 decoder heads, over the full H x D grid. ``action_dim`` of a preset is
a default: ``catok train`` takes it from the data.
"""

from __future__ import annotations

import dataclasses
import difflib
from dataclasses import dataclass

from .config import CATokConfig, DecoderConfig, EncoderConfig, LossConfig, QuantizerConfig, TrainConfig


@dataclass(frozen=True)
class Preset:
    name: str
    model: CATokConfig
    train: TrainConfig
    description: str


def _paper(name: str, horizon: int, action_dim: int, num_tokens: int, steps: int, what: str) -> Preset:
    model = CATokConfig(
        horizon=horizon,
        action_dim=action_dim,
        num_tokens=num_tokens,
        width=256,
        encoder=EncoderConfig(depth=8, num_heads=8, cnn_channels=64, patch_time=1, patch_dims=1),
        quantizer=QuantizerConfig(codebook_size=4096, code_dim=16),
        decoder=DecoderConfig(depth=8, num_heads=4),
    )
    train = TrainConfig(
        steps=steps,
        batch_size=512,
        lr=1e-4,
        weight_decay=1e-2,
        warmup_steps=1000,
        eval_every=5000,
        save_every=5000,
        log_every=100,
    )
    return Preset(name, model, train, what)


_CPU_SMALL_MODEL = CATokConfig(
    horizon=20,
    action_dim=4,
    num_tokens=16,
    width=64,
    # linear_queries: the queries start from a linear read of the chunk (docs/recipe.md, "Linear
    # queries"); a deviation from the paper's constant queries, in `small` only (`k8` turns it off).
    encoder=EncoderConfig(
        depth=2, num_heads=4, cnn_channels=32, patch_time=1, patch_dims=None, linear_queries=True
    ),
    quantizer=QuantizerConfig(codebook_size=4096, code_dim=16),
    decoder=DecoderConfig(depth=2, num_heads=4),
    # zero-start rows: half of each batch at t=0 from x_0=0, one-step decoding's start (docs/recipe.md,
    # "Zero-start rows"); beyond the paper. Main job: held-out VRR@0.02 0.768 -> 0.815.
    loss=LossConfig(zero_start_fraction=0.5),
)

# Residual scalar quantization across the token positions: 8 latents of 4 numbers per chunk, 2
# base-8 digits each (6 bits per number) on a fixed grid (docs/recipe.md, "Residual scalar
# quantization"); beyond the paper, for level-dominated data such as absolute joint targets, whose
# held-out chunks a fitted codebook does not cover. The decoder's linear read of the tokens
# (docs/recipe.md, "The decoder's linear read"), beyond the paper: held-out MSE -56 to -69% on joint
# targets at 1000 steps.
_SMALL_RVQ_MODEL = _CPU_SMALL_MODEL.replace(
    quantizer=QuantizerConfig(
        codebook_size=4096, code_dim=4, kind="rfsq", fsq_levels=(8, 8, 8, 8), l2_normalize=False,
        rvq_groups=8,
    ),
    # x-prediction with the read: -9 to -28% held-out MSE over the read alone in 6 of 6 screen pairs
    # (docs/recipe.md, "The decoder's linear read").
    decoder=dataclasses.replace(_CPU_SMALL_MODEL.decoder, linear_read=True, prediction="data"),
)

# The CPU training recipe (docs/recipe.md): peak lr 4e-3 (was 1e-3), warm-up 200 steps, cosine to
# zero, batch 64. The recipe study found the learning rate the lever at this scale. `small` and `k8`
# train 6000 steps: the main job's 12 minutes on 2 cores hold them on a machine that runs about 10
# steps/s (8000, the shipped `metaworld-mt10` weights, took 15+ minutes there; docs/training.md).
_CPU_TRAIN = TrainConfig(
    steps=6000,
    batch_size=64,
    lr=4e-3,
    weight_decay=1e-2,
    warmup_steps=200,
    eval_every=1000,
    save_every=1000,
)

PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        _paper("libero", 20, 7, 16, 300_000, "paper, LIBERO: H=20, K=16, 7-D actions"),
        _paper("bridge", 10, 7, 16, 300_000, "paper, Bridge: H=10, K=16, 7-D actions"),
        _paper("robotwin", 20, 14, 32, 200_000, "paper, RoboTwin 2.0: H=20, K=32, 14-D actions"),
        Preset(
            "small",
            _CPU_SMALL_MODEL,
            _CPU_TRAIN,
            "CPU main job: width 64, 2+2 layers, one encoder token per timestep, linear queries, "
            "half of each batch at the zero start, K=16, |C|=4096",
        ),
        Preset(
            "small-rvq",
            _SMALL_RVQ_MODEL,
            # Snap the discrete dims (a gripper's open/closed commands) when decoding: held-out
            # VRR@0.02 +0.028 on joint targets, where the switch chunks go 0.000 -> 0.219
            # (benchmarks/results/snap.md; docs/recipe.md, "Snapping discrete dims").
            _CPU_TRAIN.replace(steps=8000, discrete_levels=8),
            "`small` with residual scalar quantization across the tokens (8 latents of 4 numbers x 2 "
            "base-8 digits), the "
            "decoder's linear read and x-prediction: for absolute joint targets and other "
            "level-dominated data",
        ),
        Preset(
            "small-lin",
            # The linear code (docs/recipe.md, "The linear code path"; beyond the paper; catok.lincode):
            # no encoder, each token the grid cell of up to 5 principal components of the chunk,
            # with the K x 12 bits given to the components where they remove the most training error
            # ("Allocated levels"); token 0 the pattern of the discrete dims ("Discrete dims in a token
            # of their own"); each component's grid its training range plus 10% on each side ("A margin
            # on the grid", TrainConfig.linear_code_margin). The fitted state is saved beside the
            # normalizer. The flow decoder (x-prediction) learns what the linear read of the tokens
            # leaves. Linear start, held-out VRR@0.02, fixed levels -> allocated: joint targets 0.734
            # -> 0.985 (K = 12), teleop 0.779 -> 1.000 (24), 8 episodes 0.954 -> 1.000 (30), bimanual
            # 0.707 -> 0.952 (44) (benchmarks/results/linear_start.md). Its first 8 tokens are a code
            # of 8 tokens of their own, the rest refine it ("Coarse tokens first").
            _SMALL_RVQ_MODEL.replace(
                quantizer=QuantizerConfig(kind="linear", codebook_size=4096, code_dim=5, l2_normalize=False,
                                          coarse_tokens=8),
                decoder=dataclasses.replace(_SMALL_RVQ_MODEL.decoder, linear_read=False, prediction="data"),
            ),
            _CPU_TRAIN.replace(steps=8000, discrete_levels=8, linear_code_margin=0.1),
            "the linear code of the training chunks (one token per grid cell of up to 5 principal "
            "components, their levels allocated from the data) and a flow decoder on top: for data "
            "unlike Meta-World",
        ),
        Preset(
            "k8",
            # Constant queries: with K=8, linear queries cost 0.10 VRR@0.02 on held-out MT10
            # (benchmarks/results/k8_linear_queries/, docs/recipe.md).
            _CPU_SMALL_MODEL.replace(
                num_tokens=8, encoder=dataclasses.replace(_CPU_SMALL_MODEL.encoder, linear_queries=False)
            ),
            _CPU_TRAIN,
            "the paper's CATok_8 at CPU size: the `small` preset with K=8 and constant queries",
        ),
        Preset(
            "tiny",
            CATokConfig(
                horizon=20,
                action_dim=4,
                num_tokens=8,
                width=32,
                encoder=EncoderConfig(depth=1, num_heads=2, cnn_channels=8, cnn_layers=2, patch_dims=None),
                quantizer=QuantizerConfig(codebook_size=256, code_dim=8),
                decoder=DecoderConfig(depth=1, num_heads=2),
            ),
            TrainConfig(
                steps=200,
                batch_size=32,
                lr=2e-3,
                warmup_steps=10,
                eval_every=100,
                save_every=100,
                log_every=20,
                eval_max_chunks=256,
            ),
            "tests: seconds on one core",
        ),
    )
}


ABLATIONS = {
    "a": "CATok (conditional annealing)",
    "b": "CATok without conditional annealing",
    "c": "VQ-VAE + the same MMDiT decoder + random token masking",
    "d": "VQ-VAE + the same MMDiT decoder",
}


def ablation_config(base: CATokConfig, variant: str, mask_prob: float = 0.5) -> CATokConfig:
    """The paper's Table 3 variants of ``base``: a (unchanged), b, c, d."""
    variant = variant.lower()
    dec = base.decoder
    if variant == "a":
        return base
    if variant == "b":
        return base.replace(decoder=dataclasses.replace(dec, conditional_annealing=False))
    if variant == "c":
        return base.replace(
            decoder=dataclasses.replace(
                dec, conditional_annealing=False, objective="direct", random_token_mask_prob=mask_prob
            )
        )
    if variant == "d":
        return base.replace(decoder=dataclasses.replace(dec, conditional_annealing=False, objective="direct"))
    raise ValueError(f"unknown ablation {variant!r}; expected one of {sorted(ABLATIONS)}")


def lookup(name: str, registry: dict, what: str = "preset"):
    """``registry[name]``; an unknown name raises ValueError suggesting the nearest."""
    if name in registry:
        return registry[name]
    close = difflib.get_close_matches(name, registry, n=1, cutoff=0.0)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise ValueError(f"unknown {what} {name!r}.{hint} Available: {', '.join(registry)}")


def get_preset(name: str) -> Preset:
    """Look a preset up by name; an unknown name raises ValueError suggesting the nearest."""
    return lookup(name, PRESETS)
