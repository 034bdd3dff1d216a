"""Typed, frozen configs: the architecture of a tokenizer apart from the settings of a training run.

Axes used throughout the package: B batch, H horizon (timesteps per chunk), D action dims,
K tokens per chunk, W model width, D' codebook dim (``code_dim``), C codebook size.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal

from .retired import drop_retired


@dataclass(frozen=True)
class EncoderConfig:
    """Dual-stream (MMDiT-style) action encoder.

    The 2D CNN runs over the full [H, D] grid; its output is then cut into patches of
    ``patch_time`` timesteps x ``patch_dims`` action dims (``None`` = all dims) to form the action
    stream. ``patch_time=1, patch_dims=1`` is the paper's full-grid stream (H*D tokens);
    ``patch_dims=None`` gives one token per timestep (H tokens), the CPU presets' choice.

    ``linear_queries``: each of the K queries starts from its learnable embedding plus a linear
    read of the whole normalized chunk (one ``Linear(H*D, K*W)``), instead of the embedding alone
    (the paper). A deviation (docs/deviations.md): with constant queries the small encoder's
    attention is slow to give the K queries distinct, input-dependent content, and on data unlike
    Meta-World it underfits (docs/recipe.md).
    """

    depth: int = 2
    num_heads: int = 4
    mlp_ratio: float = 4.0
    cnn_channels: int = 32
    cnn_layers: int = 2
    patch_time: int = 1
    patch_dims: int | None = None
    linear_queries: bool = False


@dataclass(frozen=True)
class QuantizerConfig:
    """Factorized-code VQ bottleneck (ViT-VQGAN style) with an EMA codebook.

    ``dead_code_threshold`` is in units of EMA assignment count (the EMA of how many vectors of one
    batch were assigned to the code); codes below it are re-initialised from random encoder outputs
    of the current batch, and their EMA count is reset to ``dead_code_reset_count`` (a grace period:
    with the defaults, a restarted code that is never assigned is restarted again after ~15 steps).
    """

    codebook_size: int = 4096
    code_dim: int = 16
    # l2-normalize psi(q) and the codebook entries (ViT-VQGAN's "factorized and l2-normalized
    # codes"); the nearest neighbour stays Euclidean, which on the unit sphere equals cosine.
    l2_normalize: bool = True
    ema_decay: float = 0.99
    eps: float = 1e-5
    dead_code_threshold: float = 0.03
    dead_code_reset_count: float = 0.035
    # "vq": the paper's factorized VQ with an EMA codebook.
    # "rfsq": residual finite scalar quantization across the K positions (beyond the paper;
    # ``catok.quantizer.ResidualFSQ``): ``rvq_groups`` latents of len(fsq_levels) numbers per
    # chunk, each number bounded to (-1, 1); stage s of a latent is one base-L digit of every number,
    # so K / G stages give each number L^(K/G) levels on a fixed grid (no codebook to learn or die,
    # every id sequence decodes). Needs code_dim == len(fsq_levels) and l2_normalize=False.
    # "linear": the linear code (beyond the paper; ``catok.lincode``, docs/recipe.md, "The linear code
    # path"): no encoder; each token is the grid cell of code_dim numbers (at most codebook_size
    # ids), the principal components of the chunk with levels allocated per token, all fitted on the
    # training chunks by ``catok train`` and saved beside the normalizer (lincode.json,
    # lincode.safetensors). Needs l2_normalize=False; decodes by x-prediction.
    kind: Literal["vq", "rfsq", "linear"] = "vq"
    fsq_levels: tuple[int, ...] = (8, 8, 8, 8)
    # "rfsq" only: G latents of code_dim numbers per chunk, each quantized in K / G residual stages;
    # tokens 1..G are the first stage of every latent, G+1..2G the second, and so on.
    rvq_groups: int = 1
    # "linear" only: with 0 < coarse_tokens < K, the code refines successively
    # (``catok.lincode.allocation.allocate_refined``): its first coarse_tokens tokens are a code of
    # that many tokens of their own, the others add digits to it; 0: one allocation over all K.
    coarse_tokens: int = 0

    def __post_init__(self) -> None:
        if self.kind not in ("vq", "rfsq", "linear"):
            raise ValueError(f"QuantizerConfig.kind must be 'vq', 'rfsq' or 'linear', got {self.kind!r}")
        if self.kind != "vq" and self.l2_normalize:
            raise ValueError(
                f"QuantizerConfig.kind={self.kind!r} quantizes each number on a fixed grid in (-1, 1), not "
                "on the unit sphere: set l2_normalize=False"
            )
        if not isinstance(self.rvq_groups, int) or isinstance(self.rvq_groups, bool) or self.rvq_groups < 1:
            raise ValueError(f"QuantizerConfig.rvq_groups must be a positive int, got {self.rvq_groups!r}")
        c = self.coarse_tokens
        if isinstance(c, bool) or not isinstance(c, int) or c < 0:
            raise ValueError(f"QuantizerConfig.coarse_tokens must be an int >= 0, got {c!r}")
        if c and self.kind != "linear":
            raise ValueError(f"coarse_tokens={c} needs kind='linear', got kind={self.kind!r}")
        if self.rvq_groups > 1 and self.kind != "rfsq":
            raise ValueError(f"rvq_groups={self.rvq_groups} needs kind='rfsq', got kind={self.kind!r}")
        levels = tuple(self.fsq_levels)  # a JSON list when loaded from config.json
        object.__setattr__(self, "fsq_levels", levels)
        if self.kind == "linear" and self.codebook_size < 2:
            raise ValueError(f"a linear code's token needs codebook_size >= 2, got {self.codebook_size!r}")
        if self.kind == "rfsq":
            if not levels or any(not isinstance(n, int) or isinstance(n, bool) or n < 2 for n in levels):
                raise ValueError(f"fsq_levels must be ints >= 2 for kind={self.kind!r}, got {levels!r}")
            if math.prod(levels) != self.codebook_size:
                raise ValueError(
                    f"fsq_levels {levels} give {math.prod(levels)} codes but codebook_size is "
                    f"{self.codebook_size}; set codebook_size to their product"
                )
            if self.code_dim != len(levels):
                raise ValueError(
                    f"kind='rfsq' quantizes latents of len(fsq_levels) = {len(levels)} numbers, but "
                    f"code_dim is {self.code_dim}; set code_dim={len(levels)}"
                )

    @property
    def grid(self) -> bool:
        """A fixed grid of codes ("rfsq", "linear"): no entry to fill with data, none can die."""
        return self.kind in ("rfsq", "linear")


@dataclass(frozen=True)
class DecoderConfig:
    """MMDiT flow-matching velocity network with adaLN timestep conditioning."""

    depth: int = 2
    num_heads: int = 4
    mlp_ratio: float = 4.0
    # Conditional annealing: at flow time t the first floor(t*K) token embeddings are zeros.
    # False gives ablation B of the paper's Table 3.
    conditional_annealing: bool = True
    # "flow": the flow-matching decoder of the paper. "direct": the same MMDiT network used as a
    # plain VQ-VAE decoder (input x_t = 0 at t = 0, predicts the chunk in one pass) -- ablations C/D.
    objective: Literal["flow", "direct"] = "flow"
    # What the flow network outputs: "velocity" (the paper: v = x_1 - x_0, loss on v) or "data"
    # (x-prediction: the network outputs x_1; the solver uses v = (x1_hat - x_t) / (1 - t) and the
    # loss is on x1_hat, i.e. the velocity loss weighted by (1 - t)). With "data" one Euler step
    # from x_0 returns x1_hat itself, and the network never has to cancel its input noise.
    prediction: Literal["velocity", "data"] = "velocity"
    # Probability of masking each token at random during training when conditional annealing is
    # off (ablation C: "VQ-VAE + MMDiT + random masking").
    random_token_mask_prob: float = 0.0
    # Tail dropout (OAT's nested dropout, beyond the paper): in training, with this probability per
    # chunk, keep a uniformly drawn prefix of k in 1..K tokens and zero the rest, on top of the
    # annealing mask, so that decoding a prefix with a zeroed tail (anytime decoding) is in
    # distribution. 0 = off (the paper).
    tail_dropout_prob: float = 0.0
    # Linear read of the tokens (beyond the paper): a linear map from the K conditioning embeddings
    # (after the annealing mask) straight to the (H, D) output, added to the network's. Zero at
    # init. It gives the decoder a path that fits the level and slow shape of a chunk in a few
    # hundred steps, which the attention path learns slowly (docs/recipe.md, "The decoder's linear read").
    # A masked token enters it as its slot embedding alone, as everywhere, so annealing and
    # prefix decoding keep their meaning.
    linear_read: bool = False

    def __post_init__(self) -> None:
        if self.prediction not in ("velocity", "data"):
            raise ValueError(f"decoder.prediction must be 'velocity' or 'data', got {self.prediction!r}")
        if self.objective not in ("flow", "direct"):
            raise ValueError(f"decoder.objective must be 'flow' or 'direct', got {self.objective!r}")
        if self.objective == "direct" and self.conditional_annealing:
            raise ValueError(
                "decoder.objective='direct' (VQ-VAE) has no flow time: set conditional_annealing=False"
            )
        if not 0.0 <= self.tail_dropout_prob <= 1.0:
            raise ValueError(f"tail_dropout_prob must be in [0, 1], got {self.tail_dropout_prob}")
        if not 0.0 <= self.random_token_mask_prob < 1.0:
            raise ValueError(f"random_token_mask_prob must be in [0, 1), got {self.random_token_mask_prob}")
        if not isinstance(self.linear_read, bool):
            raise ValueError(f"decoder.linear_read must be a bool, got {self.linear_read!r}")


@dataclass(frozen=True)
class LossConfig:
    """L = L_FM + alpha * L_smooth + beta * L_VQ (paper Eq. 5), with L1 errors (Eq. 4 and 6).

    ``L_VQ`` is the commitment term averaged over tokens and code dims (the paper's sum over K
    tokens divided by the constant K*D', which ``beta`` absorbs). Flow times are drawn from U[0, 1]
    (rectified flow).
    ``zero_start_fraction``: fraction of each batch trained at t=0 from x_0 = 0 (not a noise
    draw), exactly the point one-step decoding evaluates (it starts the ODE at x_0 = 0); the
    velocity target there is x_1 itself, which is also what the flow's own field E[x_1 - x_0 | x_t]
    is at (x_t = 0, t = 0), so it concentrates training where one-step decoding reads the field
    without changing the field. Nothing is masked at t=0, so conditional annealing is unchanged.
    Beyond the paper (docs/recipe.md, "Zero-start rows").
    """

    alpha: float = 0.5
    beta: float = 0.25
    zero_start_fraction: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.zero_start_fraction < 1.0:
            raise ValueError(
                f"loss.zero_start_fraction must be in [0, 1), got {self.zero_start_fraction!r}"
            )


@dataclass(frozen=True)
class CATokConfig:
    """Architecture of one CATok tokenizer. Derived values are properties."""

    horizon: int = 20
    action_dim: int = 7
    num_tokens: int = 16
    width: int = 128
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    quantizer: QuantizerConfig = field(default_factory=QuantizerConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    # Clamp decoded normalized chunks to [-1, 1], the normalizer's range (beyond the paper). A
    # config.json written before this field existed loads with False, so a saved tokenizer keeps
    # the actions it decoded.
    decode_clamp: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.decode_clamp, bool):
            raise ValueError(f"CATokConfig.decode_clamp must be a bool, got {self.decode_clamp!r}")
        for name in ("horizon", "action_dim", "num_tokens", "width"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"CATokConfig.{name} must be a positive int, got {value!r}")
        if self.quantizer.code_dim >= self.width:
            raise ValueError(
                f"factorized codes need code_dim < width, got code_dim={self.quantizer.code_dim}, "
                f"width={self.width}"
            )
        if self.num_tokens % self.quantizer.rvq_groups:
            raise ValueError(
                f"num_tokens {self.num_tokens} is not divisible by quantizer.rvq_groups="
                f"{self.quantizer.rvq_groups} (each latent gets num_tokens / rvq_groups stages)"
            )
        for name, heads in (("encoder", self.encoder.num_heads), ("decoder", self.decoder.num_heads)):
            if self.width % heads:
                raise ValueError(f"width {self.width} is not divisible by {name}.num_heads={heads}")
        if self.horizon % self.encoder.patch_time:
            raise ValueError(
                f"horizon {self.horizon} is not divisible by encoder.patch_time={self.encoder.patch_time}"
            )
        if self.action_dim % self.patch_dims:
            raise ValueError(
                f"action_dim {self.action_dim} is not divisible by encoder.patch_dims={self.patch_dims}"
            )

    @property
    def patch_dims(self) -> int:
        return self.encoder.patch_dims or self.action_dim

    @property
    def num_action_patches(self) -> int:
        return (self.horizon // self.encoder.patch_time) * (self.action_dim // self.patch_dims)

    @property
    def vocab_size(self) -> int:
        return self.quantizer.codebook_size

    def replace(self, **changes: Any) -> CATokConfig:
        """A copy with top-level fields changed (nested configs are replaced whole)."""
        return dataclasses.replace(self, **changes)

    def with_num_tokens(self, num_tokens: int) -> CATokConfig:
        """A copy with K tokens per chunk, the rule ``--num-tokens`` and ``catok-kN`` follow.

        A residual quantizer (``rvq_groups`` latents of ``num_tokens / rvq_groups`` stages each)
        keeps its stages per latent, the depth of each latent's refinement, and gets ``K / stages``
        latents, so more tokens buy more numbers at the same precision rather than finer digits of
        the same numbers. A K that is not a multiple of the stages is refused, naming the valid ones.
        A linear code is fitted for its K by ``catok train``.
        """
        groups = self.quantizer.rvq_groups
        if groups == 1:
            return self.replace(num_tokens=num_tokens)
        stages = self.num_tokens // groups
        if not isinstance(num_tokens, int) or num_tokens <= 0 or num_tokens % stages:
            raise ValueError(
                f"num_tokens {num_tokens!r} must be a positive multiple of {stages}: this "
                f"{self.quantizer.kind!r} quantizer gives each latent {stages} stages (tokens), e.g. "
                f"{', '.join(str(stages * m) for m in range(1, 6))}"
            )
        quantizer = dataclasses.replace(self.quantizer, rvq_groups=num_tokens // stages)
        return self.replace(num_tokens=num_tokens, quantizer=quantizer)

    def to_dict(self) -> dict[str, Any]:
        return {"model_type": "catok", **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CATokConfig:
        data = dict(data)
        model_type = data.pop("model_type", "catok")
        if model_type != "catok":
            raise ValueError(f"config.json has model_type={model_type!r}, expected 'catok'")
        nested = {
            "encoder": EncoderConfig,
            "quantizer": QuantizerConfig,
            "decoder": DecoderConfig,
            "loss": LossConfig,
        }
        data = drop_retired(data)
        kwargs: dict[str, Any] = {"decode_clamp": False}  # absent from configs saved before it
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"config.json has unknown fields {sorted(unknown)}; known: {sorted(known)}")
        for key, value in data.items():
            if key in nested:
                sub = nested[key]
                sub_known = {f.name for f in dataclasses.fields(sub)}
                bad = set(value) - sub_known
                if bad:
                    raise ValueError(f"config.json field {key!r} has unknown keys {sorted(bad)}")
                kwargs[key] = sub(**value)
            else:
                kwargs[key] = value
        return cls(**kwargs)


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with linear warm-up and cosine decay: the optimizer settings every trainer of the package
    shares (the tokenizer's ``TrainConfig``, the policy's and OAT's train configs extend it with their
    own defaults; ``catok.loop.run_loop`` reads it)."""

    lr: float = 1e-3
    weight_decay: float = 1e-2
    warmup_steps: int = 200
    # The cosine decays from lr to lr * min_lr_ratio.
    min_lr_ratio: float = 0.0
    # Clip the global gradient norm to this (None: no clipping).
    grad_clip: float | None = 1.0
    betas: tuple[float, float] = (0.9, 0.99)

    def __post_init__(self) -> None:
        if isinstance(self.lr, bool) or not (isinstance(self.lr, int | float) and self.lr > 0):
            raise ValueError(f"lr must be positive, got {self.lr!r}")
        if not (isinstance(self.weight_decay, int | float) and self.weight_decay >= 0):
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay!r}")
        warmup = self.warmup_steps
        if not isinstance(warmup, int) or isinstance(warmup, bool) or warmup < 0:
            raise ValueError(f"warmup_steps must be an int >= 0, got {self.warmup_steps!r}")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError(f"min_lr_ratio must be in [0, 1], got {self.min_lr_ratio!r}")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ValueError(f"grad_clip must be positive or None, got {self.grad_clip!r}")
        betas = tuple(self.betas)  # a JSON list when loaded
        if len(betas) != 2 or not all(0.0 <= b < 1.0 for b in betas):
            raise ValueError(f"betas must be two numbers in [0, 1), got {self.betas!r}")
        object.__setattr__(self, "betas", betas)

    @property
    def optim(self) -> OptimConfig:
        """The optimizer settings alone (what ``catok.loop.LoopConfig`` takes)."""
        return OptimConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(OptimConfig)})


@dataclass(frozen=True)
class TrainConfig(OptimConfig):
    """Settings of one training run (not part of the saved architecture); the optimizer's are
    ``OptimConfig``'s."""

    steps: int = 6000
    batch_size: int = 64
    stride: int = 1
    val_fraction: float = 0.1
    eval_every: int = 1000
    save_every: int = 1000
    log_every: int = 50
    eval_max_chunks: int = 2048
    seed: int = 0
    # Lay the warm-up + cosine schedule over wall-clock seconds instead of steps (benchmarks with
    # a time budget); training then stops when the time is up. Not exactly resumable.
    schedule_seconds: float | None = None
    # Exponential moving average of the weights, used for validation and the published tokenizer
    # (0 = off).
    ema_decay: float = 0.0
    # Publish the weights of the evaluation step with the lowest held-out MSE (1 flow step) rather
    # than the last ones: small data overfits. Needs a validation split.
    keep_best: bool = True
    # Action dims with at most this many distinct values in the training rows (a gripper commanded
    # open or closed) are recorded as discrete in the normalizer, and decoding snaps them to the
    # nearest recorded value (catok.normalize; beyond the paper). 0 = off (8 in `small-rvq` and `small-lin`).
    discrete_levels: int = 0
    # quantizer.kind "linear" only: each principal component's grid spans its training range
    # widened by this fraction of the range on each side, so that held-out chunks a little beyond
    # the training chunks stay on its fine cells (farther out, a new fit's outer cells grow,
    # ``catok.lincode.grid.compand``; docs/recipe.md, "A margin on the grid"); 0 is the training
    # range itself. The discrete dims (``discrete_levels``) get the pattern token.
    linear_code_margin: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        margin = self.linear_code_margin
        if isinstance(margin, bool) or not (isinstance(margin, int | float) and 0.0 <= margin <= 1.0):
            raise ValueError(f"linear_code_margin must be in [0, 1], got {self.linear_code_margin!r}")
        if self.steps <= 0:
            raise ValueError(f"steps must be positive, got {self.steps}")
        if self.batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {self.batch_size}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.stride <= 0:
            raise ValueError(f"stride must be positive, got {self.stride}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if not isinstance(self.discrete_levels, int) or isinstance(self.discrete_levels, bool) \
                or self.discrete_levels < 0:
            raise ValueError(f"discrete_levels must be an int >= 0, got {self.discrete_levels!r}")

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)
