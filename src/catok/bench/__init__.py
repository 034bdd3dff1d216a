"""``catok bench``: every tokenizer fitted on the same training episodes, scored on the same held-out ones.

The comparison of the paper's Section 4.4 / Figure 6 (metrics as in Appendix B), measured in one run:

- fidelity and compression: tokens per chunk (mean, max), CR = H * D / mean tokens, MSE/MAE
  (normalized and raw units), VRR at each sigma, VRR x CR at sigma = 0.02;
- encode / decode throughput (chunks/s) at batch 1 and 256, flow decoders also at 10 steps;
- decodability under token errors (``drop_last``, ``replace_one``, ``random``), per decode mode;
- prefix decoding (ordered tokenizers: OAT, CATok): error vs number of tokens kept;
- a token-budget sweep of CATok (``catok-k8``, ``catok-k32``, ... next to ``catok``).

Scoring units (one q01/q99 normalizer fitted on the training chunks scores every tokenizer) are
described in ``scoring``, the token-error rules in ``corruption``.

Modules: ``fit`` (the ``--tokenizers`` entries, fitting or loading each), ``split`` (the seeded
episode split), ``scoring`` (the shared scoring space, fidelity passes, prefix decoding),
``corruption`` (token errors and decodability), ``throughput`` (chunks/s), ``suite`` (every
measurement of one tokenizer, the whole run, its summaries), ``report`` (figures and
``results.md``), ``cli`` (the ``catok bench`` sub-command).

Axes: N chunks, H horizon, D action dims, K tokens.
"""

from __future__ import annotations

from .cli import add_bench_parser, cmd_bench
from .corruption import CORRUPTIONS, corrupt, decodability
from .fit import FIT_INFO_NAME, TokenizerSpec, build_and_fit, describe, parse_tokenizers, training_record
from .report import bench_figures, results_markdown
from .scoring import HEADLINE_SIGMA, Scorer, decode_all, encode_all, is_flow_decoder, prefix_curve
from .split import split_chunks, subsample
from .suite import evaluate_one, render, run_bench, token_budget_sweep, versions
from .throughput import measure_throughput

__all__ = [
    "CORRUPTIONS",
    "FIT_INFO_NAME",
    "HEADLINE_SIGMA",
    "Scorer",
    "TokenizerSpec",
    "add_bench_parser",
    "bench_figures",
    "build_and_fit",
    "cmd_bench",
    "corrupt",
    "decodability",
    "decode_all",
    "describe",
    "encode_all",
    "evaluate_one",
    "is_flow_decoder",
    "measure_throughput",
    "parse_tokenizers",
    "prefix_curve",
    "render",
    "results_markdown",
    "run_bench",
    "split_chunks",
    "subsample",
    "token_budget_sweep",
    "training_record",
    "versions",
]
