"""The linear code (beyond the paper; docs/recipe.md, "The linear code path"): tokens that are the
grid cells of the chunk's principal components, fitted on the training chunks, decoded by a linear
read plus a flow network trained on top of it.

- ``components``: principal components and the range each is coded over (with the margin);
- ``allocation``: the K tokens' bits given to the components;
- ``patterns``: the pattern table of the discrete dims (token 0);
- ``fit``: ``fit_linear_code`` and ``LinearCodeState``, saved beside the normalizer;
- ``grid``: ids <-> cell midpoints;
- ``model``: ``LinearCode``, the bottleneck ``CATokModel`` uses for ``QuantizerConfig.kind = "linear"``.
"""

from .fit import LinearCodeState, fit_linear_code
from .model import LinearCode

__all__ = ["LinearCode", "LinearCodeState", "fit_linear_code"]
