"""Every tokenizer behind the common interface: round trips within their known error, save/load
bit-exact, validity of corrupted sequences, bad input. Small synthetic smooth chunks (H=20, D=4)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.fft import dct

from catok.baselines import TOKENIZERS, ActionTokenizer, load_tokenizer, make_tokenizer
from catok.baselines.oat import OATConfig, OATTrainConfig, register_attention_mask
from catok.normalize import QuantileNormalizer
from catok.presets import ablation_config, get_preset
from catok.tokenizer import CATokTokenizer

H, D = 20, 4


def smooth_chunks(n: int, seed: int) -> np.ndarray:
    """(n, H, D): per-dim offset + slope + two slow sinusoids (raw units, roughly [-1.5, 1.5])."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, H)[None, :, None]
    off, slope = rng.uniform(-0.8, 0.8, (n, 1, D)), rng.uniform(-0.3, 0.3, (n, 1, D))
    f, p = rng.uniform(0.3, 1.5, (n, 1, D, 2)), rng.uniform(0, 2 * np.pi, (n, 1, D, 2))
    a = rng.uniform(0.05, 0.2, (n, 1, D, 2))
    return (off + slope * t + (a * np.sin(2 * np.pi * f * t[..., None] + p)).sum(-1)).astype(np.float32)


TRAIN, VAL = smooth_chunks(512, 0), smooth_chunks(64, 1)


def norm_unclipped(tok: ActionTokenizer, raw: np.ndarray) -> np.ndarray:
    """Raw -> normalized units without clipping (so decoder overshoot is measured, not hidden)."""
    lo, hi = tok.normalizer.q_low.astype(np.float64), tok.normalizer.q_high.astype(np.float64)
    return (raw - (hi + lo) / 2) / ((hi - lo) / 2)


def norm_target(tok: ActionTokenizer, raw: np.ndarray) -> np.ndarray:
    """What a tokenizer sees: the clipped normalized chunk."""
    return tok.normalizer.normalize(torch.from_numpy(raw)).numpy().astype(np.float64)


def mse_vs_zeros(tok: ActionTokenizer, raw: np.ndarray) -> tuple[float, float]:
    target = norm_target(tok, raw)
    pred = norm_unclipped(tok, tok.decode(tok.encode(raw)))
    return float(((pred - target) ** 2).mean()), float((target**2).mean())


def assert_save_load_bit_exact(tok: ActionTokenizer, tmp_path) -> ActionTokenizer:
    tok.save_pretrained(tmp_path / "tok")
    again = load_tokenizer(tmp_path / "tok")
    assert type(again) is type(tok) and again.name == tok.name
    assert again.vocab_size == tok.vocab_size and again.num_tokens == tok.num_tokens
    ids, ids2 = tok.encode(VAL), again.encode(VAL)
    if tok.fixed_length:
        np.testing.assert_array_equal(ids, ids2)
    else:
        assert len(ids) == len(ids2) and all(np.array_equal(a, b) for a, b in zip(ids, ids2, strict=True))
    np.testing.assert_array_equal(tok.decode(ids), again.decode(ids))
    return again


def random_fixed_tokens(tok: ActionTokenizer, n: int = 16) -> np.ndarray:
    return np.random.default_rng(3).integers(0, tok.vocab_size, (n, tok.num_tokens))


# ---- registry / protocol -------------------------------------------------------------------------
def test_registry_names_and_typo():
    assert set(TOKENIZERS) == {"bin", "fast", "oat", "catok", "catok-b", "catok-c", "catok-d"}
    with pytest.raises(ValueError, match="Did you mean 'fast'"):
        make_tokenizer("fats", H, D)
    assert make_tokenizer("bin", H, D).num_tokens == H * D


def test_unfitted_and_bad_mode():
    tok = make_tokenizer("bin", H, D)
    with pytest.raises(RuntimeError, match="fit"):
        tok.encode(VAL)
    tok.fit(TRAIN)
    with pytest.raises(ValueError, match="mode"):
        tok.decode(tok.encode(VAL), mode="lenient")


def test_load_tokenizer_missing_folder(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_tokenizer(tmp_path / "nope")


# ---- BIN -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bin_tok():
    return make_tokenizer("bin", H, D).fit(TRAIN)


def test_bin_error_within_half_a_bin(bin_tok):
    ids = bin_tok.encode(VAL)
    assert ids.shape == (len(VAL), H * D) and ids.dtype == np.int64
    assert ids.min() >= 0 and ids.max() < 256
    err = np.abs(norm_unclipped(bin_tok, bin_tok.decode(ids)) - norm_target(bin_tok, VAL))
    assert err.max() <= bin_tok.bin_width / 2 + 1e-6
    # row-major over [time, dim]: token h * D + d encodes actions[h, d]
    one = np.zeros((H, D), np.float32) + (bin_tok.normalizer.q_low + bin_tok.normalizer.q_high) / 2
    one[3, 2] = bin_tok.normalizer.q_high[2]
    single = bin_tok.encode(one)
    assert single.shape == (H * D,) and single[3 * D + 2] == 255
    assert (np.delete(single, 3 * D + 2) >= 127).all()


def test_bin_validity_save_load_and_bad_input(bin_tok, tmp_path):
    out = bin_tok.decode_with_validity(random_fixed_tokens(bin_tok))
    assert out.actions.shape == (16, H, D) and out.valid.all()
    assert_save_load_bit_exact(bin_tok, tmp_path)
    with pytest.raises(ValueError, match="outside"):
        bin_tok.decode(np.full((1, H * D), 256))
    with pytest.raises(ValueError, match="expected 80 tokens"):
        bin_tok.decode(np.zeros((1, 7), np.int64))
    bad = VAL.copy()
    bad[0, 1, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        bin_tok.encode(bad)
    with pytest.raises(ValueError, match="horizon"):
        bin_tok.encode(VAL[:, :10])


# ---- FAST ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fast_tok():
    return make_tokenizer("fast", H, D).fit(TRAIN)


def test_fast_follows_the_reference_pipeline(fast_tok):
    coef = np.around(dct(norm_target(fast_tok, TRAIN), axis=1, norm="ortho") * 10)
    assert fast_tok.min_token == coef.min() and fast_tok.max_token == coef.max()
    ids = fast_tok.encode(VAL)
    assert isinstance(ids, list) and all(i.dtype == np.int64 and i.ndim == 1 for i in ids)
    lengths = np.array([len(i) for i in ids])
    assert lengths.max() <= fast_tok.num_tokens and lengths.mean() < H * D / 2  # it compresses
    assert max(int(i.max()) for i in ids) < fast_tok.vocab_size <= 1024
    # the BPE string of a chunk is chr(coefficient - min_token), row-major over [frequency, dim]
    c = np.around(dct(norm_target(fast_tok, VAL[:1]), axis=1, norm="ortho") * 10)[0]
    text = fast_tok._require_bpe().decode(ids[0].tolist())
    assert [ord(ch) + fast_tok.min_token for ch in text] == c.reshape(-1).astype(int).tolist()


def test_fast_round_trip_at_default_scale(fast_tok):
    actions, valid = fast_tok.decode_with_validity(fast_tok.encode(VAL))
    assert valid.all()
    err = norm_unclipped(fast_tok, actions) - norm_target(fast_tok, VAL)
    # each DCT coefficient is off by at most half a rounding step
    assert np.abs(dct(err, axis=1, norm="ortho")).max() <= 0.5 / 10 + 1e-5
    assert (err**2).mean() < 1e-3


def test_fast_exact_up_to_rounding_at_large_scale():
    scale = 1000.0
    tok = make_tokenizer("fast", H, D, scale=scale, vocab_size=16384).fit(TRAIN)
    actions, valid = tok.decode_with_validity(tok.encode(TRAIN[:64]))
    assert valid.all()
    err = norm_unclipped(tok, actions) - norm_target(tok, TRAIN[:64])
    assert np.abs(dct(err, axis=1, norm="ortho")).max() <= 0.5 / scale + 1e-5
    # in time: each dim's column error has L2 norm <= sqrt(H) * 0.5 / scale (orthonormal inverse)
    assert np.sqrt((err**2).sum(axis=1)).max() <= np.sqrt(H) * 0.5 / scale + 1e-5


def test_fast_strict_and_relaxed_on_corrupted_sequences(fast_tok):
    ids = fast_tok.encode(VAL[:8])
    dropped = [i[:-1] for i in ids]
    actions, valid = fast_tok.decode_with_validity(dropped, mode="strict")
    assert not valid.any()
    centre = (fast_tok.normalizer.q_low + fast_tok.normalizer.q_high) / 2  # zeros in normalized units
    np.testing.assert_allclose(actions, np.broadcast_to(centre, actions.shape), atol=1e-6)
    relaxed, valid_r = fast_tok.decode_with_validity(dropped, mode="relaxed")
    assert valid_r.all() and relaxed.shape == (8, H, D)
    # relaxed pads the missing (highest) frequencies with zeros: close to the full decode
    full = fast_tok.decode(ids)
    assert np.abs(relaxed - full).mean() < np.abs(actions - full).mean()
    # one sequence, unbatched
    assert fast_tok.decode(ids[0]).shape == (H, D)
    assert fast_tok.decode_with_validity([np.zeros(0, np.int64), ids[0]]).valid.tolist() == [False, True]


def test_fast_bad_tokens_and_save_load(fast_tok, tmp_path):
    with pytest.raises(ValueError, match="outside"):
        fast_tok.decode([np.array([0, fast_tok.vocab_size])])
    with pytest.raises(ValueError, match="outside"):
        fast_tok.decode([np.array([-1])])
    with pytest.raises(TypeError, match="integer"):
        fast_tok.decode([np.array([1.0, 2.0])])
    with pytest.raises(ValueError, match="empty batch"):
        fast_tok.decode([])
    assert_save_load_bit_exact(fast_tok, tmp_path)


def test_fast_vocab_too_small_for_the_scale():
    with pytest.raises(ValueError, match="too small"):
        make_tokenizer("fast", H, D, scale=1000.0, vocab_size=1024).fit(TRAIN)


# ---- OAT -----------------------------------------------------------------------------------------
OAT_TINY = OATConfig(width=32, encoder_depth=1, decoder_depth=1, num_heads=2, num_tokens=8)
OAT_TRAIN = OATTrainConfig(batch_size=32, lr=3e-3, warmup_steps=10)


@pytest.fixture(scope="module")
def oat_tok():
    torch.set_num_threads(1)
    return make_tokenizer("oat", H, D, config=OAT_TINY, train_config=OAT_TRAIN).fit(TRAIN, steps=150)


def test_oat_register_mask():
    m = register_attention_mask(2, 3)  # True = blocked; rows/cols: a0 a1 r0 r1 r2
    expected = np.array([[0, 0, 1, 1, 1], [0, 0, 1, 1, 1], [0, 0, 0, 1, 1], [0, 0, 0, 0, 1], [0, 0, 0, 0, 0]],
                        bool)
    np.testing.assert_array_equal(m.numpy(), expected)
    assert OAT_TINY.prefix_lengths == (1, 2, 4, 8) and OATConfig(num_tokens=6).prefix_lengths == (1, 2, 4, 6)


def test_oat_earlier_tokens_ignore_later_registers(oat_tok):
    x = torch.from_numpy(norm_target(oat_tok, VAL[:4]).astype(np.float32))
    model = oat_tok.model
    with torch.no_grad():
        before = model.latent(x)
        saved = model.registers.clone()
        model.registers[:, 3:] += torch.randn_like(model.registers[:, 3:])
        after = model.latent(x)
        model.registers.copy_(saved)
    torch.testing.assert_close(before[:, :3], after[:, :3], rtol=0, atol=1e-6)
    assert (before[:, 3:] - after[:, 3:]).abs().max() > 1e-3


def test_oat_trains_and_prefix_decodes(oat_tok):
    mse, zeros = mse_vs_zeros(oat_tok, VAL)
    assert mse < 0.5 * zeros, (mse, zeros)
    ids = oat_tok.encode(VAL)
    assert ids.shape == (len(VAL), 8) and ids.max() < 1000
    np.testing.assert_array_equal(oat_tok.prefix_decode(ids, 8), oat_tok.decode(ids))
    target = norm_target(oat_tok, VAL)
    errs = [((norm_unclipped(oat_tok, oat_tok.prefix_decode(ids, k)) - target) ** 2).mean() for k in (1, 8)]
    assert errs[1] < errs[0]  # nested dropout: more tokens, less error
    # tokens beyond k have exactly no effect
    other = ids.copy()
    other[:, 2:] = np.random.default_rng(0).integers(0, 1000, other[:, 2:].shape)
    np.testing.assert_array_equal(oat_tok.prefix_decode(ids, 2), oat_tok.prefix_decode(other, 2))
    with pytest.raises(ValueError, match="prefix length"):
        oat_tok.prefix_decode(ids, 9)


def test_oat_validity_and_save_load(oat_tok, tmp_path):
    assert oat_tok.decode_with_validity(random_fixed_tokens(oat_tok)).valid.all()
    with pytest.raises(ValueError, match="outside"):
        oat_tok.decode(np.full((1, 8), 1000))
    assert_save_load_bit_exact(oat_tok, tmp_path)


def test_oat_budget():
    tok = make_tokenizer("oat", H, D, config=OAT_TINY, train_config=OAT_TRAIN)
    tok.fit(TRAIN[:128], budget_seconds=0.5)
    assert 5 < tok.fit_info["steps"] < 10**9  # stopped by the time budget, not by a step cap


# ---- CATok and its ablations ---------------------------------------------------------------------
TINY = get_preset("tiny")


def tiny_catok(variant: str) -> CATokTokenizer:
    return make_tokenizer(variant, H, D, model_config=TINY.model, train_config=TINY.train)


@pytest.fixture(scope="module")
def catok_tok():
    torch.set_num_threads(1)
    return tiny_catok("catok").fit(TRAIN, steps=300)


@pytest.mark.parametrize("variant", ["catok-b"])
def test_catok_flow_ablation_beats_zeros(variant):
    tok = tiny_catok(variant).fit(TRAIN, steps=300)
    mse, zeros = mse_vs_zeros(tok, VAL)
    assert mse < 0.8 * zeros, (mse, zeros)


@pytest.mark.parametrize("variant", ["catok-c", "catok-d"])
def test_catok_vqvae_ablations_beat_zeros(variant):
    tok = tiny_catok(variant).fit(TRAIN, steps=200)
    mse, zeros = mse_vs_zeros(tok, VAL)
    assert mse < 0.8 * zeros, (mse, zeros)


def test_catok_trains_prefix_and_save_load(catok_tok, tmp_path):
    assert catok_tok.name == "catok" and catok_tok.fit_info["steps"] == 300
    mse, zeros = mse_vs_zeros(catok_tok, VAL)
    assert mse < 0.8 * zeros, (mse, zeros)
    ids = catok_tok.encode(VAL)
    assert ids.shape == (len(VAL), TINY.model.num_tokens)
    np.testing.assert_array_equal(catok_tok.prefix_decode(ids, 8), catok_tok.decode(ids))
    other = ids.copy()
    other[:, 3:] = (other[:, 3:] + 1) % catok_tok.vocab_size
    np.testing.assert_array_equal(catok_tok.prefix_decode(ids, 3), catok_tok.prefix_decode(other, 3))
    assert not np.array_equal(catok_tok.decode(ids), catok_tok.decode(other))
    assert catok_tok.decode_with_validity(random_fixed_tokens(catok_tok), num_steps=2).valid.all()
    again = assert_save_load_bit_exact(catok_tok, tmp_path)
    plain = CATokTokenizer.from_pretrained(tmp_path / "tok")  # the folder is a plain CATok folder
    np.testing.assert_array_equal(plain.encode(VAL), again.encode(VAL))


@pytest.mark.parametrize("variant", ["catok", "catok-b", "catok-c", "catok-d"])
def test_catok_variants_round_trip_their_name(variant, tmp_path):
    letter = {"catok": "a", "catok-b": "b", "catok-c": "c", "catok-d": "d"}[variant]
    config = ablation_config(TINY.model, letter)
    assert tiny_catok(variant).config == config
    norm = QuantileNormalizer.fit(TRAIN.reshape(-1, D))
    tok = CATokTokenizer(config, norm)
    assert tok.name == variant
    again = assert_save_load_bit_exact(tok, tmp_path)
    assert again.config == config
    ids = tok.encode(VAL[:4])
    np.testing.assert_array_equal(again.prefix_decode(ids, 2), tok.prefix_decode(ids, 2))


def test_catok_budget():
    tok = tiny_catok("catok")
    tok.fit(TRAIN[:128], budget_seconds=2.0)
    assert 5 <= tok.fit_info["steps"] < 10**9  # stopped by the time budget, not by a step cap


def test_catok_is_an_action_tokenizer_itself(catok_tok, tmp_path):
    from catok.interface import ActionTokenizer

    fresh = tiny_catok("catok-b")
    assert type(fresh) is CATokTokenizer and isinstance(fresh, ActionTokenizer) and fresh.name == "catok-b"
    with pytest.raises(RuntimeError, match="catok-b tokenizer is not fitted"):
        fresh.encode(VAL)
    with pytest.raises(RuntimeError, match="not fitted"):
        fresh.save_pretrained(tmp_path / "unfitted")
    ids = catok_tok.encode(VAL[:6])
    with pytest.raises(ValueError, match=f"time_horizon=3 does not match .* time_horizon={H}"):
        catok_tok.decode(ids, 3)  # FAST's positional (time_horizon, action_dim), not num_steps
    np.testing.assert_array_equal(catok_tok.decode(ids, H, D), catok_tok.decode(ids))
    assert catok_tok(VAL[:6]) == ids.tolist()  # the processor-style call
    catok_tok.encode_search = 2
    try:
        np.testing.assert_array_equal(catok_tok.encode(VAL[:6]), catok_tok.encode(VAL[:6], search=2))
        np.testing.assert_array_equal(catok_tok.encode(VAL[:6], search=0), ids)
    finally:
        catok_tok.encode_search = 0
