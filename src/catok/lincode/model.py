"""``LinearCode``: the bottleneck of a linear-code tokenizer (``QuantizerConfig.kind = "linear"``).

Beyond the paper (docs/recipe.md, "The linear code path"). The ids are not learned: each is the
grid cell (``catok.lincode.grid``) of the chunk's principal components, fitted on the training
chunks (``fit_linear_code``). Every fitted layer is a buffer built from the fitted state:

- the encoding map, chunk -> numbers: number ``slots[j]`` reads component j as
  s = 2 (c_j - lo_j) / (hi_j - lo_j) - 1, companded into (-1, 1) (``grid.compand``: s itself up
  to 0.9, beyond it outer cells that grow with the distance; a state fitted without it clips to
  [-1, 1]);
- a successive-refinement code (``LinearCodeState.refine``): a further digit of component j reads
  where in the cell of j's previous digit (L levels) the value lies, as a number in [-1, 1] of
  its own: r' = L (r - midpoint of r's cell); in the read it weighs 1 / L of the previous digit,
  so the digits together are one grid with the product of their levels, and a prefix without the
  further digits reads the coarse cell's middle;
- the read, numbers -> chunk: mean + sum_j component_j (half_j v_j + mid_j), the linear decode the
  flow network's output is added to (x-prediction), each component's value expanded back from its
  digits (``grid.expand``) where the code is companded. A token left out of a prefix reads as the
  middle of its grid (v = 0); a token that conditional annealing masks at flow time t reads the
  numbers of the current estimate of the chunk instead (``CATokModel.fixed_read``);
- with discrete dims, token 0 is the index of the nearest pattern of those dims in the pattern
  table, and decoding writes that pattern back into them.

The one learned layer here is phi (``proj_out``: d numbers -> width), which embeds each token's
cell midpoints for the flow network, as the other bottlenecks' phi does.

Axes: B batch, H horizon, D action dims, K tokens, d numbers per token, W width, C ids per token.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..quantizer import VQOutput, _track_usage
from .fit import LinearCodeState
from .grid import compand, expand, grid_ids, value_tables


class LinearCode(nn.Module):
    """(B, H, D) normalized chunks -> ``VQOutput``; the fitted layers are non-persistent buffers
    (the state is saved apart from the weights, ``LinearCodeState.save``)."""

    def __init__(self, config, state: LinearCodeState) -> None:
        super().__init__()
        q = config.quantizer
        self.config = q
        k, d, hd = config.num_tokens, q.code_dim, config.horizon * config.action_dim
        if config.decoder.prediction != "data":
            raise ValueError("a linear-code tokenizer decodes by x-prediction (its read is an estimate of "
                             f"the chunk): decoder.prediction must be 'data', got "
                             f"{config.decoder.prediction!r}")
        if state.num_tokens != k or any(len(row) != d for row in state.token_levels):
            raise ValueError(f"the linear code's fitted state has {state.num_tokens} tokens of "
                             f"{len(state.token_levels[0])} numbers; the config has K = {k} of code_dim {d}")
        if state.mean.shape[0] != hd:
            raise ValueError(f"the linear code was fitted on chunks of {state.mean.shape[0]} numbers, the "
                             f"config has H x D = {hd}")
        self.state = state
        self.compand = state.compand
        self.num_tokens, self.per_token = k, d
        self.chunk_shape = (config.horizon, config.action_dim)
        self.proj_out = nn.Linear(d, config.width)  # phi
        half, mid = (state.hi - state.lo) / 2, (state.hi + state.lo) / 2
        enc_w = torch.zeros(k * d, hd, dtype=torch.float64)
        enc_b = torch.zeros(k * d, dtype=torch.float64)
        read_w = torch.zeros(hd, k * d, dtype=torch.float64)
        const = state.mean.double().clone()
        flat_levels = torch.tensor([v for row in state.token_levels for v in row], dtype=torch.float64)
        scale = torch.ones(k * d, dtype=torch.float64)  # each number's weight in its component's value
        comp_of = torch.full((k * d,), -1, dtype=torch.long)
        for j, slot in enumerate(state.slots):
            comp = state.components[j].double()
            enc_w[slot] = comp / half[j]
            enc_b[slot] = -(state.mean.double() @ comp + mid[j]) / half[j]
            read_w[:, slot] = comp * half[j]
            const += comp * mid[j]
            comp_of[slot] = j
        last = dict(enumerate(state.slots))  # component -> its latest digit
        depth_of = {s: 0 for s in state.slots}
        self.refine_steps: list[tuple[list[int], list[int]]] = []  # per depth: (numbers, parents)
        for j, slot in state.refine:
            parent = last[j]
            scale[slot] = scale[parent] / flat_levels[parent]
            read_w[:, slot] = state.components[j].double() * half[j] * scale[slot]
            comp_of[slot], last[j] = j, slot
            depth_of[slot] = depth_of[parent] + 1
            while len(self.refine_steps) < depth_of[slot]:
                self.refine_steps.append(([], []))
            self.refine_steps[depth_of[slot] - 1][0].append(slot)
            self.refine_steps[depth_of[slot] - 1][1].append(parent)
        self.register_buffer("flat_levels", flat_levels.float(), persistent=False)
        self.register_buffer("scale", scale.float(), persistent=False)
        self.register_buffer("comp_of", comp_of, persistent=False)
        self.register_buffer("first_slots", torch.tensor(state.slots, dtype=torch.long), persistent=False)
        # For ``cell_bounds`` / ``project``: each number's weight in its component's value (K*d, n),
        # each component's finest cell half-width with every digit kept (n,), and the encoding map
        # and read of the components' values.
        n = len(state.slots)
        used = comp_of >= 0
        comp_sum = torch.zeros(k * d, n, dtype=torch.float64)
        comp_sum[used.nonzero()[:, 0], comp_of[used]] = scale[used]
        finest = torch.full((n,), torch.inf, dtype=torch.float64).scatter_reduce(
            0, comp_of[used], (scale / flat_levels)[used], "amin")
        first = list(state.slots)
        for name, tensor in (("comp_sum", comp_sum), ("finest_half", finest), ("comp_enc_w", enc_w[first]),
                             ("comp_enc_b", enc_b[first]), ("comp_read", read_w[:, first].T)):
            self.register_buffer(name, tensor.float().contiguous(), persistent=False)
        values, token_book, levels, place = value_tables(state.token_levels, q.codebook_size)
        for name, tensor in (("enc_w", enc_w), ("enc_b", enc_b), ("read_w", read_w), ("read_b", const),
                             ("codebook", values), ("levels", levels)):
            self.register_buffer(name, tensor.float().contiguous(), persistent=False)
        self.register_buffer("token_book", token_book, persistent=False)  # (K,) token -> table
        self.register_buffer("place", place.long(), persistent=False)  # (K, d)
        if state.discrete_dims:
            self.register_buffer("discrete_index", torch.tensor(state.discrete_dims), persistent=False)
            self.register_buffer("patterns", state.patterns.float().contiguous(), persistent=False)
        self.register_buffer("ema_count", torch.zeros(q.codebook_size))  # usage statistics only
        self.last_num_restarts = torch.zeros((), dtype=torch.long)

    @property
    def codebook_size(self) -> int:
        return self.config.codebook_size

    @torch.no_grad()
    def pattern_ids(self, x1: torch.Tensor) -> torch.Tensor:
        """(B, H, D) -> (B,) the nearest pattern of the discrete dims (Euclidean; the first, most
        frequent, of equally near ones)."""
        sub = x1[:, :, self.discrete_index].flatten(1)  # (B, H * n)
        return torch.cdist(sub.float(), self.patterns.flatten(1).float()).argmin(dim=1)

    def numbers(self, x1: torch.Tensor) -> torch.Tensor:
        """(B, H, D) -> (B, K, d) the numbers the ids are the grid cells of, in [-1, 1]."""
        z = self._refined(self._squash(F.linear(x1.flatten(1), self.enc_w, self.enc_b)))
        z = z.view(-1, self.num_tokens, self.per_token)
        if not self.state.discrete_dims:
            return z
        first = torch.zeros_like(z[:, :1])
        pid = self.pattern_ids(x1).to(z.dtype)
        first[:, 0, 0] = 2 * (pid + 0.5) / self.codebook_size - 1  # the midpoint of the pattern's cell
        return torch.cat([first, z[:, 1:]], dim=1)

    def _squash(self, s: torch.Tensor) -> torch.Tensor:
        """The encoding map's values -> numbers in [-1, 1]: companded, or clipped (no ``compand``)."""
        return s.clamp(-1.0, 1.0) if self.compand is None else compand(s, *self.compand)

    def _expand(self, z: torch.Tensor) -> torch.Tensor:
        """Components' numbers -> their values (``grid.expand``), finite (+-1 reads as the value
        whose number is 1 - 1e-6); the identity without ``compand``."""
        return z if self.compand is None else expand(z.clamp(-1 + 1e-6, 1 - 1e-6), *self.compand)

    def _refined(self, z: torch.Tensor) -> torch.Tensor:
        """(B, K*d) numbers with the first digits set -> with every further digit set: the place
        of the previous digit's value in its cell, r' = L (r - midpoint), in [-1, 1]."""
        for numbers, parents in self.refine_steps:
            r, lv = z[:, parents], self.flat_levels[parents]
            j = torch.minimum((((r + 1) / 2) * lv).floor(), lv - 1)
            z = z.clone()
            z[:, numbers] = (lv * (r - (2 * (j + 0.5) / lv - 1))).clamp(-1.0, 1.0)
        return z

    def annealed_values(self, values: torch.Tensor, estimate: torch.Tensor, annealed: torch.Tensor
                        ) -> torch.Tensor:
        """(B, K, d) cell midpoints, (B, H, D) estimate, (B or 1, K) bool -> the numbers the read of
        ``CATokModel.fixed_read`` takes: the annealed tokens' numbers from the estimate, so that each
        component with an annealed digit reads the estimate's value (clipped to its grid) whatever
        the digits kept: its first annealed digit carries what the kept ones leave, the others 0."""
        mask = annealed[..., None].expand_as(values) if annealed.dim() == 2 else annealed
        u = self.linear_numbers(estimate)  # (B, K, d): a component's value at its first digit
        if not self.refine_steps:
            return torch.where(mask, u, values)
        v = values.flatten(1)
        a = mask.expand_as(values).flatten(1)
        target = u.flatten(1)[:, self.first_slots]  # (B, n)
        used = self.comp_of >= 0
        kept = torch.where(a | ~used, 0.0, v * self.scale)
        known = torch.zeros_like(target).index_add_(1, self.comp_of[used], kept[:, used])
        rest = target - known
        out = torch.where(a, 0.0, v)
        placed = torch.zeros_like(target, dtype=torch.bool)
        for numbers in [self.first_slots.tolist()] + [n for n, _ in self.refine_steps]:
            comp = self.comp_of[numbers]
            put = a[:, numbers] & ~placed[:, comp]
            out[:, numbers] = torch.where(put, rest[:, comp] / self.scale[numbers], out[:, numbers])
            placed[:, comp] |= put
        return out.view_as(values)

    def values(self, indices: torch.Tensor) -> torch.Tensor:
        """(B, K) int64 -> (B, K, d) each token's cell midpoints."""
        return self.codebook[self.token_book, indices]

    def lookup(self, indices: torch.Tensor) -> torch.Tensor:
        """(B, K) int64 -> (B, K, W) phi of each token's cell midpoints."""
        return self.proj_out(self.values(indices))

    def table_lookup(self, indices: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
        """``lookup`` from ``table`` = phi(codebook) (U, C, W), computed once."""
        return table[self.token_book, indices]

    def linear_numbers(self, x: torch.Tensor) -> torch.Tensor:
        """(B, H, D) -> (B, K, d) the encoding map's numbers, companded or clipped into [-1, 1] and
        not rounded to the grid (the pattern token's are 0: its read is zero)."""
        z = self._squash(F.linear(x.flatten(1), self.enc_w, self.enc_b))
        return z.view(-1, self.num_tokens, self.per_token)

    def beyond_grid(self, x: torch.Tensor) -> torch.Tensor:
        """(B, H, D) -> (B,) bool: the chunks with a number outside its grid (a principal component
        beyond its training range and the margin), which the code puts on its outer cells (or
        clips, without ``compand``)."""
        c = F.linear(x.flatten(1), self.comp_enc_w, self.comp_enc_b)  # (B, n): the other numbers read 0
        return (c.abs() > 1.0 + 1e-6).any(dim=1)

    def cell_bounds(self, indices: torch.Tensor, keep: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, K) ids -> (B, n) lower and upper bounds of each principal component's value (in the
        units of its first number) in the cells the ids name: the finest cell of the digits ``keep``
        keeps (all: None; a further digit counts with its parents only), -inf / +inf for a
        component with no digit kept and on the open side of the grid's outer cells (a chunk
        beyond the grid has its component there)."""
        v = self.values(indices).flatten(1)  # (B, K*d) the digits' cell midpoints
        if keep is None:
            centre = v @ self.comp_sum
            half = self.finest_half.expand_as(centre)
        else:
            kept = keep[..., None].expand(-1, -1, self.per_token).flatten(1).expand(v.shape[0], -1)
            valid = torch.zeros_like(kept)
            valid[:, self.first_slots] = kept[:, self.first_slots]
            for numbers, parents in self.refine_steps:
                valid[:, numbers] = kept[:, numbers] & valid[:, parents]
            centre = torch.where(valid, v, 0.0) @ self.comp_sum
            used = self.comp_of >= 0
            width = torch.where(valid, self.scale / self.flat_levels, torch.inf)[:, used]
            half = torch.full_like(centre, torch.inf).scatter_reduce_(
                1, self.comp_of[used].expand_as(width), width, "amin")
        eps = 1e-6
        low = torch.where(centre - half <= -1.0 + eps, -torch.inf, centre - half)
        high = torch.where(centre + half >= 1.0 - eps, torch.inf, centre + half)
        if self.compand is None:
            return low, high
        return (torch.where(low.isinf(), low, self._expand(low)),
                torch.where(high.isinf(), high, self._expand(high)))

    def project(self, x: torch.Tensor, bounds: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """Decoded (B, H, D) -> the nearest chunk whose principal components lie within ``bounds``
        (``cell_bounds`` of its ids). Every chunk with those ids lies in that set, and the
        components are orthonormal, so the move brings a decoded chunk no farther from any chunk
        the ids can code, its ground truth included (beyond the paper; docs/recipe.md,
        "Multi-step decoding of the linear code")."""
        flat = x.flatten(1)
        c = F.linear(flat, self.comp_enc_w, self.comp_enc_b)  # (B, n) unclipped
        delta = torch.minimum(torch.maximum(c, bounds[0]), bounds[1]) - c
        return (flat + delta @ self.comp_read).view_as(x)

    def read(self, values: torch.Tensor, active: torch.Tensor | None) -> torch.Tensor:
        """(B, K, d) cell midpoints, (B or 1, K) bool (None: all) -> (B, H, D) the linear decode."""
        if active is not None:
            values = values * active[..., None].to(values.dtype)
        if self.compand is None:
            out = F.linear(values.flatten(1), self.read_w, self.read_b)  # (B, H*D)
        else:  # each component's value expanded from its digits' number
            out = torch.addmm(self.read_b, self._expand(values.flatten(1) @ self.comp_sum), self.comp_read)
        return out.view(values.shape[0], *self.chunk_shape)

    def write_patterns(
        self, x: torch.Tensor, indices: torch.Tensor, keep: torch.Tensor | None
    ) -> torch.Tensor:
        """Decoded (B, H, D) with the discrete dims set to the pattern token 0 names (where kept)."""
        if not self.state.discrete_dims:
            return x
        known = indices[:, 0] if keep is None else indices[:, 0].where(keep[:, 0], -1)
        sub = self.patterns[known.clamp(min=0) % self.patterns.shape[0]]  # (B, H, n)
        write = (known >= 0).view(-1, 1, 1)
        x = x.clone()
        x[:, :, self.discrete_index] = torch.where(write, sub.to(x.dtype), x[:, :, self.discrete_index])
        return x

    def ids(self, x1: torch.Tensor) -> torch.Tensor:
        """(B, H, D) -> (B, K) the token ids alone (``forward`` without the embeddings)."""
        return grid_ids(self.numbers(x1), self.levels, self.place)

    def forward(self, x1: torch.Tensor) -> VQOutput:
        z = self.numbers(x1)  # (B, K, d)
        indices = grid_ids(z.detach(), self.levels, self.place)  # (B, K)
        if self.training:
            _track_usage(self.ema_count, indices, self.config.ema_decay)
        return VQOutput(self.lookup(indices), indices, x1.new_zeros(()), z)
