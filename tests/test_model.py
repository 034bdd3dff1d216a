import dataclasses
import json
import re

import pytest
import torch

from catok import get_preset
from catok.config import CATokConfig, DecoderConfig, EncoderConfig, QuantizerConfig
from catok.model import CATokModel
from catok.presets import ablation_config


def tiny_model(**decoder_kw) -> CATokModel:
    cfg = get_preset("tiny").model
    if decoder_kw:
        cfg = cfg.replace(decoder=dataclasses.replace(cfg.decoder, **decoder_kw))
    torch.manual_seed(0)
    model = CATokModel(cfg).eval()
    # adaLN-Zero starts with zero modulation/output: randomize so that the test is not vacuous.
    with torch.no_grad():
        for p in model.decoder.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    return model


def test_masked_tokens_have_exactly_no_effect():
    model = tiny_model()
    k = model.config.num_tokens
    x_t = torch.randn(5, 20, 4)
    tokens = torch.randn(5, k, model.config.width)
    for t_val in (0.0, 0.1, 0.3, 0.55, 0.99):
        t = torch.full((5,), t_val)
        n_masked = int(t_val * k)
        other = tokens.clone()
        other[:, :n_masked] = torch.randn(5, n_masked, model.config.width) * 100
        v1, v2 = model.decoder(x_t, t, tokens), model.decoder(x_t, t, other)
        assert torch.equal(v1, v2), f"masked tokens changed v at t={t_val}"
        if n_masked < k:  # an active token does change v
            changed = tokens.clone()
            changed[:, n_masked] += 1.0
            assert not torch.equal(v1, model.decoder(x_t, t, changed))


def test_without_annealing_leading_tokens_act_late():
    model = tiny_model(conditional_annealing=False)
    x_t, tokens = torch.randn(3, 20, 4), torch.randn(3, model.config.num_tokens, model.config.width)
    t = torch.full((3,), 0.9)
    other = tokens.clone()
    other[:, 0] += 5.0
    assert not torch.equal(model.decoder(x_t, t, tokens), model.decoder(x_t, t, other))


def test_loss_is_finite_and_backpropagates_into_encoder():
    model = tiny_model().train()
    out = model.loss(torch.rand(8, 20, 4) * 2 - 1)
    assert torch.isfinite(out.loss)
    out.loss.backward()
    assert model.encoder.queries.grad is not None and model.encoder.queries.grad.abs().sum() > 0
    assert set(out.metrics) >= {"l_fm", "l_smooth", "l_vq", "batch_codes_used"}


@pytest.mark.parametrize("variant", ["a", "b", "c", "d"])
def test_ablations_build_and_decode(variant):
    cfg = ablation_config(get_preset("tiny").model, variant)
    model = CATokModel(cfg)
    loss = model.loss(torch.rand(4, 20, 4))
    loss.loss.backward()
    model.eval()
    assert model.decode(model.encode(torch.rand(4, 20, 4)), num_steps=3).shape == (4, 20, 4)


def test_full_grid_encoder_shapes():
    cfg = CATokConfig(
        horizon=10,
        action_dim=7,
        num_tokens=4,
        width=32,
        encoder=EncoderConfig(depth=1, num_heads=2, cnn_channels=4, patch_time=1, patch_dims=1),
        quantizer=QuantizerConfig(codebook_size=32, code_dim=8),
        decoder=DecoderConfig(depth=1, num_heads=2),
    )
    assert cfg.num_action_patches == 70
    model = CATokModel(cfg).eval()
    assert model.encode(torch.rand(3, 10, 7)).shape == (3, 4)


def test_config_validation_errors():
    with pytest.raises(ValueError, match="code_dim < width"):
        CATokConfig(width=16, quantizer=QuantizerConfig(code_dim=16))
    with pytest.raises(ValueError, match="patch_time"):
        CATokConfig(horizon=10, encoder=EncoderConfig(patch_time=3))
    with pytest.raises(ValueError, match="conditional_annealing"):
        DecoderConfig(objective="direct")


def test_config_dict_round_trip():
    cfg = get_preset("libero").model
    assert CATokConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown fields"):
        CATokConfig.from_dict({**cfg.to_dict(), "bogus": 1})


def test_linear_queries_read_the_chunk_and_round_trip():
    base = get_preset("tiny").model
    cfg = base.replace(encoder=dataclasses.replace(base.encoder, linear_queries=True))
    assert CATokConfig.from_dict(cfg.to_dict()) == cfg
    torch.manual_seed(0)
    model = CATokModel(cfg)
    assert model.encoder.query_in.in_features == cfg.horizon * cfg.action_dim
    x = torch.rand(8, cfg.horizon, cfg.action_dim) * 2 - 1
    model.loss(x)  # the first training batch initializes the codebook from these very vectors
    out = model.loss(torch.rand(8, cfg.horizon, cfg.action_dim) * 2 - 1)
    out.loss.backward()
    assert model.encoder.query_in.weight.grad.abs().sum() > 0  # the read is trained
    # The read changes the latent: zeroing it gives a different encoding of the same chunks.
    with torch.no_grad():
        before = model.encoder(x)
        model.encoder.query_in.weight.zero_()
        model.encoder.query_in.bias.zero_()
        assert not torch.allclose(before, model.encoder(x))
    assert CATokModel(base).encoder.query_in is None  # off by default (the paper's encoder)


def test_linear_read_sees_only_active_tokens_trains_and_round_trips():
    model = tiny_model(linear_read=True)
    cfg, k, w = model.config, model.config.num_tokens, model.config.width
    assert CATokConfig.from_dict(cfg.to_dict()) == cfg
    old = cfg.to_dict()
    del old["decoder"]["linear_read"]  # a config saved before the field existed loads without it
    assert CATokConfig.from_dict(old).decoder.linear_read is False
    assert CATokModel(get_preset("tiny").model).decoder.read is None  # off by default (the paper)
    with pytest.raises(ValueError, match="linear_read must be a bool, got 'yes'"):
        DecoderConfig(linear_read="yes")
    x_t, tokens = torch.randn(5, 20, 4), torch.randn(5, k, w)
    for t_val in (0.0, 0.3, 0.8):
        t = torch.full((5,), t_val)
        n_masked = int(t_val * k)
        other = tokens.clone()
        other[:, :n_masked] = torch.randn(5, n_masked, w) * 100
        assert torch.equal(model.decoder(x_t, t, tokens), model.decoder(x_t, t, other))
    # The read is a term of the output: zeroing it changes the velocity by exactly its value.
    t = torch.full((5,), 0.3)
    with torch.no_grad():
        cond = torch.where(model.decoder.active_tokens(t)[..., None], tokens, 0.0) + model.decoder.token_pos
        read = model.decoder.read(cond.flatten(1)).view(5, 20, 4)
        full = model.decoder(x_t, t, tokens)
        model.decoder.read.weight.zero_()
        model.decoder.read.bias.zero_()
        torch.testing.assert_close(full - read, model.decoder(x_t, t, tokens))
    assert read.abs().max() > 0.05  # not vacuous
    fresh = CATokModel(cfg).train()
    assert fresh.decoder.read.weight.abs().sum() == 0  # zero at init
    fresh.loss(torch.rand(8, 20, 4) * 2 - 1).loss.backward()
    assert fresh.decoder.read.weight.grad.abs().sum() > 0  # and trained


def test_decode_clamps_to_the_normalized_range_and_never_adds_error():
    model = tiny_model()
    with torch.no_grad():  # a large output head: the unclamped decode leaves [-1, 1]
        for p in model.decoder.parameters():
            p.mul_(4.0)
    ids = torch.randint(0, model.config.vocab_size, (64, model.config.num_tokens))
    with torch.no_grad():
        raw = model._decode(ids, 1, None, None, False)
        out = model.decode(ids, 1, lean=False)
        lean = model.decode(ids, 1, lean=True)
    assert raw.abs().max() > 1.0  # the test is not vacuous
    assert out.abs().max() <= 1.0
    torch.testing.assert_close(lean, out, atol=1e-4, rtol=0)  # 4x weights: 4x the rounding
    gt = torch.rand_like(out) * 2 - 1  # any chunk the normalizer can produce lies in [-1, 1]
    assert ((out - gt).abs() <= (raw - gt).abs() + 1e-7).all()
    off = CATokModel(model.config.replace(decode_clamp=False)).eval()
    off.load_state_dict(model.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(off.decode(ids, 1, lean=False), raw)


def test_config_saved_before_decode_clamp_loads_without_it():
    cfg = get_preset("small").model
    assert cfg.decode_clamp
    old = cfg.to_dict()
    del old["decode_clamp"]
    assert CATokConfig.from_dict(old).decode_clamp is False
    assert CATokConfig.from_dict(cfg.to_dict()).decode_clamp is True
    with pytest.raises(ValueError, match="decode_clamp must be a bool, got 'yes'"):
        cfg.replace(decode_clamp="yes")


def test_retired_options_load_at_their_kept_value_and_are_refused_otherwise():
    """A config.json written while the retired options existed names them at their defaults (every
    shipped tokenizer does): it loads as today's config. One that set a retired option to anything
    else describes a model this code cannot build: refused, naming the option and what to do."""
    from catok.retired import RETIRED

    cfg = get_preset("small").model
    old = cfg.to_dict()
    for (section, name), kept in RETIRED.items():
        (old[section] if section else old)[name] = kept
    assert CATokConfig.from_dict(old) == cfg
    changed = {"decode_x0": "noise", "center": True, "reassign_after_update": False, "t_zero_fraction": 0.1,
               "t_sampling": "power", "t_loc": -1.0, "t_scale": 2.0, "norm": "l2"}
    for (section, name), bad in ((key, changed[key[1]]) for key in RETIRED):
        data = json.loads(json.dumps(old))
        (data[section] if section else data)[name] = bad
        if name in ("t_loc", "t_scale"):
            data["loss"]["t_sampling"] = "logit_normal"
        full = f"{section}.{name}" if section else name
        with pytest.raises(ValueError, match=rf"sets {re.escape(full)}=.*retired option.*retrain"):
            CATokConfig.from_dict(data)
    # t_loc / t_scale were read only by the non-uniform draws: with the uniform one any value loads
    data = json.loads(json.dumps(old))
    data["loss"]["t_scale"] = 3.0
    assert CATokConfig.from_dict(data) == cfg
    for kind in ("fsq", "rvq"):
        data = json.loads(json.dumps(old))
        data["quantizer"]["kind"] = kind
        with pytest.raises(ValueError, match=rf"sets quantizer.kind='{kind}', a retired option"):
            CATokConfig.from_dict(data)


@pytest.mark.parametrize("name", ["libero", "bridge", "robotwin"])
def test_paper_presets_follow_the_authors_where_the_paper_is_silent(name):
    """The paper gives no depth or heads: the presets take the authors' release (8 + 8 blocks, 4 decoder
    heads, width 256)."""
    cfg = get_preset(name).model
    assert (cfg.width, cfg.encoder.depth, cfg.decoder.depth, cfg.decoder.num_heads) == (256, 8, 8, 4)
