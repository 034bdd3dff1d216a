"""Causality probes (paper Section 4.3, Figure 5; Appendix C, Figure 8).

``entropy`` (next-token entropy of a small action-only autoregressive transformer, forward and
reversed, Figure 5a), ``probes`` (t-SNE of the token embeddings, prefix reconstruction, donor-swap
influence, single-token removal: Figures 5b-c and 8) and ``run`` (``analyze``: all of them on a
tokenizer folder, the paper's claims checked, figures and report).
"""

from .entropy import TinyGPT, entropy_probe, next_token_entropy, pad_sequences, slope_ci
from .probes import catok_probes, donor_swap_matrix, prefix_curve, removal_matrix, token_embeddings_tsne
from .run import analyze, claims, render, report_markdown

__all__ = ["TinyGPT", "analyze", "catok_probes", "claims", "donor_swap_matrix", "entropy_probe",
           "next_token_entropy", "pad_sequences", "prefix_curve", "removal_matrix", "render",
           "report_markdown", "slope_ci", "token_embeddings_tsne"]
