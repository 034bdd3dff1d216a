"""Encode-time search (catok.search): ids chosen by decoded error never reconstruct worse."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from catok import get_preset
from catok.model import CATokModel
from catok.normalize import QuantileNormalizer
from catok.search import candidate_ids, search_ids
from catok.tokenizer import CATokTokenizer


def random_model(**quantizer_kw) -> CATokModel:
    cfg = get_preset("tiny").model
    if quantizer_kw:
        cfg = cfg.replace(quantizer=dataclasses.replace(cfg.quantizer, **quantizer_kw))
    torch.manual_seed(0)
    model = CATokModel(cfg)
    with torch.no_grad():  # adaLN-Zero starts at zero output: randomize so that decoding varies
        for p in model.decoder.parameters():
            p.add_(torch.randn_like(p) * 0.1)
        model.quantizer.codebook.copy_(torch.nn.functional.normalize(torch.randn_like(model.quantizer.codebook)))
    return model.eval()


def chunks(n: int, cfg) -> torch.Tensor:
    gen = torch.Generator().manual_seed(1)
    return (torch.rand(n, cfg.horizon, cfg.action_dim, generator=gen) * 2 - 1).cumsum(1).clamp(-1, 1)


def errors(model, ids, x):
    with torch.no_grad():
        return (model.decode(ids, 1) - x).pow(2).sum(dim=(1, 2))


def test_search_never_reconstructs_worse_and_usually_better():
    model = random_model()
    x = chunks(64, model.config)
    with torch.no_grad():
        plain = model.encode(x)
        found = search_ids(model, x, candidates=4, sweeps=2)
    assert found.shape == plain.shape and found.dtype == torch.int64
    assert int(found.min()) >= 0 and int(found.max()) < model.config.vocab_size
    before, after = errors(model, plain, x), errors(model, found, x)
    assert (after <= before + 1e-6).all()  # the current id is always a candidate
    assert (after < before - 1e-6).float().mean() > 0.5  # not vacuous: most chunks move
    with torch.no_grad():  # a second sweep never undoes the first
        one = search_ids(model, x, candidates=4, sweeps=1)
    assert (after <= errors(model, one, x) + 1e-6).all()


def test_candidates_are_the_nearest_codes_and_one_candidate_is_the_plain_vq():
    model = random_model()
    x = chunks(16, model.config)
    with torch.no_grad():
        cand = candidate_ids(model, x, 5)  # (B, K, 5)
        assert torch.equal(cand[..., 0], model.encode(x))
        assert torch.equal(search_ids(model, x, candidates=1), model.encode(x))
        z = model.quantizer.project(model.encoder(x)).reshape(-1, model.quantizer.codebook.shape[1])
        dist = torch.cdist(z, model.quantizer.codebook)  # (B*K, C)
        picked = dist.gather(1, cand.reshape(-1, 5))
    assert (picked[:, 1:] >= picked[:, :-1] - 1e-5).all()  # nearest first
    assert torch.allclose(picked[:, -1], dist.topk(5, largest=False).values[:, -1], atol=1e-5)


def test_bad_search_settings_are_refused_with_the_value():
    model = random_model()
    x = chunks(4, model.config)
    with pytest.raises(ValueError, match=r"candidates must be in \[1, 256\], got 0"):
        search_ids(model, x, candidates=0)
    with pytest.raises(ValueError, match="sweeps must be a positive int, got 0"):
        search_ids(model, x, candidates=2, sweeps=0)
    grid = random_model(kind="rfsq", l2_normalize=False, fsq_levels=(4, 4, 4, 4), code_dim=4,
                        codebook_size=256)
    with pytest.raises(ValueError, match="needs the VQ codebook; this tokenizer's quantizer is 'rfsq'"):
        search_ids(grid, x, candidates=2)
    norm = QuantileNormalizer(np.full(4, -1.0, np.float32), np.ones(4, np.float32))
    tok = CATokTokenizer(model.config, norm, model)
    with pytest.raises(ValueError, match="search must be 0 .* got 1"):
        tok.encode(x.numpy(), search=1)


def test_tokenizer_encode_with_search_takes_raw_chunks_in_batches():
    model = random_model()
    norm = QuantileNormalizer(np.full(4, -2.0, np.float32), np.full(4, 2.0, np.float32))
    tok = CATokTokenizer(model.config, norm, model)
    raw = chunks(10, model.config).numpy() * 2  # raw units: the normalizer halves them
    tok.batch_size = 12  # parts of 3 chunks with 4 candidates: the search runs in several parts
    ids = tok.encode(raw, search=4)
    whole = search_ids(model, norm.normalize(torch.as_tensor(raw)), candidates=4)
    assert isinstance(ids, np.ndarray) and ids.shape == (10, model.config.num_tokens)
    np.testing.assert_array_equal(ids, whole.numpy())
    assert tok.encode(raw[0], search=4).shape == (model.config.num_tokens,)
