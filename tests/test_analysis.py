import json

import numpy as np
import pytest
import torch

from catok import CATokTokenizer, get_preset
from catok.analysis import (
    analyze,
    donor_swap_matrix,
    next_token_entropy,
    prefix_curve,
    removal_matrix,
    slope_ci,
    token_embeddings_tsne,
)
from catok.presets import ablation_config
from catok.train import train


@pytest.fixture(scope="module")
def x_val(tiny_trained, mt10):
    from catok.data.episodes import ChunkDataset

    ds = ChunkDataset(mt10, np.asarray(tiny_trained.split["val"]), 20)
    chunks = ds.chunks(np.linspace(0, len(ds) - 1, 64).astype(np.int64))
    return tiny_trained.tokenizer.normalizer.normalize(torch.from_numpy(chunks))


@pytest.fixture(scope="module")
def no_annealing(mt10, tmp_path_factory):
    preset = get_preset("tiny")
    cfg = ablation_config(preset.model, "b")
    out = tmp_path_factory.mktemp("tok_b")
    return train(mt10, cfg, preset.train.replace(steps=40, save_every=40, eval_every=40), out, progress=False)


def test_donor_swap_support_is_triangular_with_annealing(tiny_trained, x_val):
    res = donor_swap_matrix(tiny_trained.tokenizer, x_val, num_times=16)
    mat = np.asarray(res["matrix"])
    k = tiny_trained.tokenizer.num_tokens
    assert mat.shape == (k, 16)
    times = np.asarray(res["times"])
    for i in range(k):
        masked = times >= (i + 1) / k
        assert np.all(mat[i, masked] == 0.0), f"token {i} acts after t = {(i + 1) / k}"
        assert np.all(mat[i, ~masked] > 0), f"token {i} never acts where it is active"
    assert res["triangular"] and res["max_outside_support"] == 0.0


def test_donor_swap_support_not_triangular_without_annealing(no_annealing, x_val):
    res = donor_swap_matrix(no_annealing.tokenizer, x_val, num_times=16)
    assert not res["triangular"] and res["max_outside_support"] > 0


def test_removal_and_prefix_fields(tiny_trained, x_val):
    tok = tiny_trained.tokenizer
    rm = removal_matrix(tok, x_val, num_steps=2)
    mat = np.asarray(rm["matrix"])
    assert mat.shape == (tok.num_tokens, tok.action_dim)
    # row k by hand: mean over chunks and time of |decode(all) - decode(token k zeroed)| per dim
    with torch.no_grad():
        ids = tok.model.encode(x_val)
        full = tok.model.decode(ids, 2)
        for k in (0, tok.num_tokens - 1):
            keep = torch.ones_like(ids, dtype=torch.bool)
            keep[:, k] = False
            by_hand = (tok.model.decode(ids, 2, keep=keep) - full).abs().mean(dim=(0, 1)).numpy()
            np.testing.assert_allclose(mat[k], by_hand, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(rm["per_token"], mat.mean(1), rtol=1e-12)
    pr = prefix_curve(tok, x_val, num_steps=2)
    assert set(pr["error"]) == {str(n) for n in range(tok.num_tokens + 1)}
    # keeping every token is the ordinary decode
    with torch.no_grad():
        full = tok.model.decode(tok.model.encode(x_val), 2)
    assert pr["error"][str(tok.num_tokens)] == pytest.approx(float(((full - x_val) ** 2).mean()), rel=1e-6)
    assert np.asarray(pr["example"]["reconstruction"]["0"]).shape == (20, 4)


def test_tsne_fields(tiny_trained, x_val):
    ts = token_embeddings_tsne(tiny_trained.tokenizer, x_val[:16])
    assert np.asarray(ts["xy"]).shape == (16 * 8, 2)
    assert ts["slot"] == list(range(8)) * 16  # chunk-major: the K slots of chunk 0, then chunk 1, ...
    # the score is the silhouette of the returned map by slot (xy is stored rounded to 1e-3)
    from sklearn.metrics import silhouette_score

    assert ts["silhouette_by_slot"] == pytest.approx(silhouette_score(ts["xy"], ts["slot"]), abs=1e-3)


def test_entropy_probe_detects_predictable_positions():
    # position 0 uniform over 8 symbols; position 1 a deterministic function of position 0;
    # position 2 uniform again: H = [log 8, 0, log 8] up to training error.
    rng = np.random.default_rng(0)
    a = rng.integers(0, 8, 4000)
    ids = np.stack([a, (a + 3) % 8, rng.integers(0, 8, 4000)], axis=1)
    mask = np.ones_like(ids, bool)
    res = next_token_entropy(
        ids[:3000], mask[:3000], ids[3000:], mask[3000:], vocab_size=8, seed=0, steps=300
    )
    h = res["entropy"]
    assert h[0] == pytest.approx(np.log(8), abs=0.1) and h[2] == pytest.approx(np.log(8), abs=0.1)
    assert h[1] < 0.3


def test_slope_ci():
    out = slope_ci([[3, 2, 1], [3.2, 2, 0.8], [2.8, 2, 1.2]])
    assert out["slope"] == pytest.approx(-2.0) and out["ci95"][0] < -2 < out["ci95"][1]


def test_analyze_end_to_end(tiny_trained, no_annealing, mt10, tmp_path):
    res = analyze(
        str(tiny_trained.out_dir),
        mt10,
        str(tmp_path),
        compare=["bin", "fast", f"catok-b={no_annealing.out_dir}"],
        seeds=(0, 1),
        entropy_steps=20,
        entropy_batch=32,
        max_chunks=48,
        num_steps=2,
        num_times=8,
        progress=False,
    )
    saved = json.loads((tmp_path / "analysis.json").read_text())
    for key in ("forward", "reverse", "forward_slope", "reverse_slope"):
        assert key in saved["entropy"]
    assert len(saved["entropy"]["forward"]) == 8
    assert np.asarray(saved["donor_swap"]["matrix"]).shape == (8, 8)
    assert np.asarray(saved["removal"]["matrix"]).shape == (8, 4)
    assert set(saved["prefix"]["error"]) == {str(n) for n in range(9)}
    assert len(saved["compare"]["bin"]["entropy"]["forward"]) == 80  # H x D tokens
    assert saved["compare"]["catok-b"]["donor_swap"]["triangular"] is False
    # the tokenizer's own held-out episodes, recorded
    assert saved["split"]["from"] == "split.json" and saved["split"]["val"] == tiny_trained.split["val"]
    report = (tmp_path / "report.md").read_text()
    assert f"of {len(tiny_trained.split['val'])} held-out episodes" in report
    assert "| claim |" in report and "entropy.png" in report
    for png in ("entropy.png", "tsne.png", "prefix.png", "influence.png"):
        assert (tmp_path / png).stat().st_size > 1000
    assert res["claims"] and all(isinstance(c["supported"], bool) for c in res["claims"])
    assert isinstance(CATokTokenizer.from_pretrained(tiny_trained.out_dir), CATokTokenizer)


def test_pad_sequences_to_a_fixed_length():
    from catok.analysis import pad_sequences

    ids, mask = pad_sequences([np.array([1, 2, 3]), np.array([4])], pad=9, length=2)
    assert ids.tolist() == [[1, 2], [4, 9]] and mask.tolist() == [[True, True], [True, False]]


def test_split_keeps_saved_held_out_ids_when_training_ids_run_past_the_data(mt10):
    """A tokenizer trained on the data plus added episodes (training ids past its end) is still
    scored on its own held-out episodes; only a held-out id past the end falls back."""
    from catok.analysis.run import _split_chunks

    n = mt10.num_episodes
    val = [3, 7]
    saved = {"train": [0, 1, 2, n, n + 5], "val": val, "seed": 0, "val_fraction": 0.1}
    _, val_chunks, record = _split_chunks(mt10, 20, saved)
    assert record["from"] == "split.json"
    assert record["val"] == val and record["train"] == [0, 1, 2]
    assert record["train_ids_past_data"] == 2
    from catok.data.episodes import ChunkDataset

    assert np.array_equal(val_chunks, ChunkDataset(mt10, np.asarray(val), 20).chunks())

    _, _, fallback = _split_chunks(mt10, 20, {**saved, "val": [3, n]})
    assert fallback["from"] == "split_data"
