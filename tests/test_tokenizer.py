import json

import numpy as np
import pytest
import torch

from catok import CATokTokenizer, QuantileNormalizer


@pytest.fixture(scope="module")
def tok(tiny_trained):
    return tiny_trained.tokenizer


@pytest.fixture(scope="module")
def chunks(mt10):
    from catok.data.episodes import ChunkDataset

    return ChunkDataset(mt10, np.arange(5), 20).chunks(np.arange(0, 200, 7))


def test_properties(tok):
    assert (tok.vocab_size, tok.num_tokens, tok.horizon, tok.action_dim) == (256, 8, 20, 4)


def test_encode_decode_types_and_shapes(tok, chunks):
    ids = tok.encode(chunks)
    assert isinstance(ids, np.ndarray) and ids.dtype == np.int64 and ids.shape == (len(chunks), 8)
    assert ((ids >= 0) & (ids < tok.vocab_size)).all()
    out = tok.decode(ids, num_steps=1)
    assert isinstance(out, np.ndarray) and out.shape == chunks.shape and out.dtype == np.float32
    single = tok.encode(torch.from_numpy(chunks[0]))
    assert isinstance(single, torch.Tensor) and single.dtype == torch.int64 and single.shape == (8,)
    assert torch.equal(single, torch.from_numpy(ids[0]))
    dec = tok.decode(single)
    assert isinstance(dec, torch.Tensor) and dec.shape == (20, 4)


def test_decode_deterministic_and_seeded(tok, chunks):
    ids = tok.encode(chunks)
    a, b = tok.decode(ids, num_steps=4), tok.decode(ids, num_steps=4)
    assert np.array_equal(a, b)
    s1, s2, s3 = (tok.decode(ids, num_steps=4, seed=s) for s in (1, 1, 2))
    assert np.array_equal(s1, s2) and not np.array_equal(s1, s3)


def test_decode_is_the_model_decode_unnormalized(tok, chunks, mt10):
    # raw = normalized * (q99 - q01) / 2 + (q99 + q01) / 2 per dim, with no clipping of the output
    ids = tok.encode(chunks)
    with torch.no_grad():
        norm = tok.model.decode(torch.from_numpy(ids), 2).double().numpy()
    low, high = tok.normalizer.q_low.astype(np.float64), tok.normalizer.q_high.astype(np.float64)
    half = np.where((high - low) / 2 < tok.normalizer.eps, 1.0, (high - low) / 2)
    raw = norm * half + (high + low) / 2
    assert tok.normalizer.levels == ()  # the tiny preset records no discrete dims
    np.testing.assert_allclose(tok.decode(ids, num_steps=2), raw, atol=1e-5)
    # MT10's gripper takes 4 values in training (-1, 0, 0.6, 1): with them recorded, decoding snaps
    # that dim to the nearest one and leaves the others as they were
    snapping = CATokTokenizer(tok.config, tok.normalizer.with_levels(mt10.actions, 8), tok.model)
    assert snapping.normalizer.discrete_dims == [3]
    levels = np.asarray(dict(snapping.normalizer.levels)[3])
    np.testing.assert_allclose(levels, [-1.0, 0.0, 0.6, 1.0], atol=1e-6)
    raw[..., 3] = levels[np.abs(raw[..., 3, None] - levels).argmin(-1)]
    np.testing.assert_allclose(snapping.decode(ids, num_steps=2), raw, atol=1e-5)


def test_save_load_bit_exact(tok, chunks, tmp_path):
    tok.save_pretrained(tmp_path / "t")
    assert sorted(p.name for p in (tmp_path / "t").iterdir()) == [
        "config.json",
        "model.safetensors",
        "normalizer.json",
    ]
    again = CATokTokenizer.from_pretrained(tmp_path / "t")
    for (k, v), (k2, v2) in zip(
        tok.model.state_dict().items(), again.model.state_dict().items(), strict=True
    ):
        assert k == k2 and torch.equal(v, v2), k
    ids = tok.encode(chunks)
    assert np.array_equal(again.encode(chunks), ids)
    assert np.array_equal(again.decode(ids, num_steps=3), tok.decode(ids, num_steps=3))
    assert np.array_equal(again.normalizer.q_low, tok.normalizer.q_low)


def test_normalizer_round_trip_and_constant_dims():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(1000, 3)).astype(np.float32)
    a[:, 1] = 0.7  # constant dim
    norm = QuantileNormalizer.fit(a)
    assert norm.constant_dims == [1]
    x = torch.from_numpy(a)
    n = norm.normalize(x)
    assert n.abs().max() <= 1 and torch.isfinite(n).all()
    assert torch.all(n[:, 1] == 0)
    inside = (x[:, 0] >= float(norm.q_low[0])) & (x[:, 0] <= float(norm.q_high[0]))
    torch.testing.assert_close(norm.unnormalize(n)[inside, 0], x[inside, 0], atol=1e-5, rtol=0)
    torch.testing.assert_close(norm.unnormalize(n)[:, 1], x[:, 1])
    assert norm.normalize(torch.tensor([[float(norm.q_low[0]), 0.7, float(norm.q_high[2])]])).tolist() == [
        [-1.0, 0.0, 1.0]
    ]
    assert (
        QuantileNormalizer.from_dict(json.loads(json.dumps(norm.to_dict()))).q_low.tolist()
        == norm.q_low.tolist()
    )


def test_normalizer_discrete_levels_found_snapped_and_saved():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(1000, 4)).astype(np.float32)
    a[:, 1] = rng.choice([-0.04, 0.08], 1000)  # a gripper: open / closed
    a[:, 2] = rng.choice([-1.0, 0.0, 0.6, 1.0], 1000)
    a[:, 3] = 0.5  # constant: centred, not discrete
    assert QuantileNormalizer.fit(a).levels == ()  # off unless asked
    norm = QuantileNormalizer.fit(a, max_levels=4)
    assert norm.discrete_dims == [1, 2] and norm.constant_dims == [3]
    np.testing.assert_allclose(dict(norm.levels)[1], [-0.04, 0.08], rtol=1e-6)
    assert QuantileNormalizer.fit(a, max_levels=3).discrete_dims == [1]  # 4 values > 3
    assert QuantileNormalizer.fit(a[:16], max_levels=4).levels == ()  # too few rows to tell
    x = torch.tensor([[0.3, -0.9, 0.2, 0.0], [0.3, 0.1, 0.35, 0.0]])  # normalized
    snapped = norm.snap(x)
    raw = norm.unnormalize(snapped)
    torch.testing.assert_close(raw[:, 1], torch.tensor([-0.04, 0.08]))
    torch.testing.assert_close(raw[:, 2], torch.tensor([0.0, 0.6]))
    assert torch.equal(snapped[:, [0, 3]], x[:, [0, 3]])  # the other dims are untouched
    again = QuantileNormalizer.from_dict(json.loads(json.dumps(norm.to_dict())))
    assert again.levels == norm.levels
    old = {k: v for k, v in norm.to_dict().items() if k != "levels"}  # a file from before levels
    assert QuantileNormalizer.from_dict(old).levels == ()
    with pytest.raises(ValueError, match=r"levels of dim 7 are invalid: \[0.0, 1.0\]"):
        QuantileNormalizer.from_dict({**old, "levels": {"7": [0.0, 1.0]}})
    with pytest.raises(ValueError, match="max_levels must be an int >= 0, got -1"):
        norm.with_levels(a, -1)


# ---- bad input ----------------------------------------------------------------------------------
def test_nan_actions_named(tok, chunks):
    bad = chunks.copy()
    bad[3, 7, 2] = np.nan
    with pytest.raises(ValueError, match="chunk 3, timestep 7, dim 2"):
        tok.encode(bad)
    bad[3, 7, 2] = np.inf
    with pytest.raises(ValueError, match="NaN/inf"):
        tok.encode(bad)


@pytest.mark.parametrize(
    "shape,match",
    [
        ((2, 10, 4), "horizon 10"),
        ((2, 20, 7), "action dim 7"),
        ((0, 20, 4), "empty batch"),
        ((20,), r"\[B, H, D\]"),
    ],
)
def test_bad_action_shapes(tok, shape, match):
    with pytest.raises(ValueError, match=match):
        tok.encode(np.zeros(shape, np.float32))


def test_bad_action_type(tok):
    with pytest.raises(TypeError, match="numpy array or a torch tensor"):
        tok.encode("not an array")


@pytest.mark.parametrize(
    "tokens,match",
    [
        (np.full((2, 8), 256), r"outside \[0, 256\)"),
        (np.full((1, 8), -1), "outside"),
        (np.zeros((2, 7), np.int64), "expected 8 tokens"),
        (np.zeros((0, 8), np.int64), "empty batch"),
        (np.zeros((2, 8), np.float32), "integer ids"),
        (np.zeros((1, 2, 8), np.int64), r"\[B, K\]"),
    ],
)
def test_bad_tokens(tok, tokens, match):
    with pytest.raises((ValueError, TypeError), match=match):
        tok.decode(tokens)


def test_bad_num_steps(tok):
    with pytest.raises(ValueError, match="num_steps"):
        tok.decode(np.zeros(8, np.int64), num_steps=0)


def test_missing_and_corrupted_folder(tok, tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        CATokTokenizer.from_pretrained(tmp_path / "nope")
    path = tok.save_pretrained(tmp_path / "t")
    (path / "normalizer.json").unlink()
    with pytest.raises(FileNotFoundError, match="normalizer.json"):
        CATokTokenizer.from_pretrained(path)
    path = tok.save_pretrained(tmp_path / "t")
    data = (path / "model.safetensors").read_bytes()
    (path / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="corrupted"):
        CATokTokenizer.from_pretrained(path)
    path = tok.save_pretrained(tmp_path / "t")
    (path / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a valid CATok config"):
        CATokTokenizer.from_pretrained(path)
    path = tok.save_pretrained(tmp_path / "t")
    cfg = json.loads((path / "config.json").read_text())
    cfg["width"] = 64
    (path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="does not match"):
        CATokTokenizer.from_pretrained(path)


def test_failed_save_leaves_old_folder_intact(tok, tmp_path, monkeypatch):
    path = tok.save_pretrained(tmp_path / "t")
    before = {p.name: p.read_bytes() for p in path.iterdir()}

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr("catok.interface.save_file", boom)
    with pytest.raises(OSError, match="disk full"):
        tok.save_pretrained(path)
    assert {p.name: p.read_bytes() for p in path.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["t"]  # no temp folder left behind


def test_save_load_with_linear_queries(chunks, tmp_path):
    import dataclasses

    from catok import get_preset
    from catok.model import CATokModel

    base = get_preset("tiny").model
    cfg = base.replace(encoder=dataclasses.replace(base.encoder, linear_queries=True))
    torch.manual_seed(0)
    model = CATokModel(cfg)
    norm = QuantileNormalizer.fit(chunks.reshape(-1, 4))
    model.train()
    for _ in range(3):  # move the EMA codebook off its initial values
        model.loss(norm.normalize(torch.from_numpy(chunks)))
    tok = CATokTokenizer(cfg, norm, model.eval())
    again = CATokTokenizer.from_pretrained(tok.save_pretrained(tmp_path / "t"))
    assert again.model.config == cfg
    assert torch.equal(again.model.quantizer.codebook, model.quantizer.codebook)
    ids = tok.encode(chunks)
    assert np.array_equal(again.encode(chunks), ids)
    assert np.array_equal(again.decode(ids, num_steps=2), tok.decode(ids, num_steps=2))
