"""K chosen from the data (catok.sizing): the search, the refusals, and `catok train`'s default."""

import dataclasses
import json

import numpy as np
import pytest

from catok import get_preset, sizing
from catok.data.synthetic import generate


def _score(vrr02, vrr05=1.0):
    return {"vrr@0.02": vrr02, "vrr@0.05": vrr05, "mse": 0.0, "p99_chunk_error": 0.0}


def test_search_finds_the_smallest_k_that_meets_the_target():
    calls = []

    def evaluate(k):  # precision grows with K and reaches 1 at K = 13
        calls.append(k)
        return _score(min(1.0, 0.5 + 0.04 * k))

    k, tried, reason = sizing.search_smallest(evaluate, _score(1.0), 2, 40)
    assert k == 13 and reason.startswith("the smallest K")
    assert tried[13]["vrr@0.02"] >= 1.0 and tried[12]["vrr@0.02"] < 1.0
    assert len(calls) == len(set(calls)) <= 8  # bisection, each K scored once


def test_search_keeps_the_plateau_when_no_k_reaches_the_target():
    def evaluate(k):  # held-out chunks beyond the training range: a plateau at 0.95 from K = 20 on
        return _score(min(0.95, 0.5 + 0.0225 * k))

    k, tried, reason = sizing.search_smallest(evaluate, _score(1.0), 2, 40)
    assert k == 20 and "no K up to 40 reaches the target" in reason
    assert tried[40]["vrr@0.02"] == pytest.approx(0.95)


@pytest.mark.parametrize("bad", [0, -3, "0", "x", "1.5", True, 2.0])
def test_a_bad_num_tokens_is_refused_naming_it(bad):
    with pytest.raises(ValueError, match="positive integer or 'auto'") as e:
        sizing.parse_num_tokens(bad)
    assert repr(bad) in str(e.value)


def test_parse_num_tokens_accepts_auto_ints_and_none():
    assert sizing.parse_num_tokens("auto") == "auto"
    assert sizing.parse_num_tokens("12") == 12 and sizing.parse_num_tokens(7) == 7
    assert sizing.parse_num_tokens(None) is None


def _tiny_default(action_dim, steps=3):
    """The default preset (small-lin) at width 32, 1 + 1 layers, for a few steps."""
    preset = get_preset(sizing.DEFAULT_PRESET)
    cfg = preset.model.replace(action_dim=action_dim, width=32)
    cfg = cfg.replace(encoder=dataclasses.replace(cfg.encoder, depth=1),
                      decoder=dataclasses.replace(cfg.decoder, depth=1))
    tcfg = preset.train.replace(steps=steps, eval_every=steps, save_every=steps, log_every=1, warmup_steps=1)
    return cfg, tcfg


def test_choose_num_tokens_meets_fasts_precision_and_a_lower_target_needs_fewer_tokens():
    from catok.data.episodes import ChunkDataset, split_data
    from catok.train import fit_normalizer

    data = generate("joint", num_episodes=30, seed=1)
    split = split_data(data, 0.2, 0)
    norm = fit_normalizer(data, split.train, 0, max_levels=8)
    cfg, _ = _tiny_default(data.action_dim)
    tr, va = ChunkDataset(data, split.train, 20).chunks(), ChunkDataset(data, split.val, 20).chunks()
    choice = sizing.choose_num_tokens(cfg, tr, va, norm, discrete_dims=norm.discrete_dims)
    k = choice["num_tokens"]
    assert choice["target"]["source"].startswith("FAST")
    cand = {c["num_tokens"]: c for c in choice["candidates"]}
    if choice["reason"].startswith("the smallest K"):
        assert cand[k]["vrr@0.02"] >= choice["fast"]["vrr@0.02"]
        assert cand[k]["vrr@0.05"] >= choice["fast"]["vrr@0.05"]
        below = [n for n in cand if n < k]
        assert all(cand[n]["vrr@0.02"] < choice["target"]["vrr@0.02"]
                   or cand[n]["vrr@0.05"] < choice["target"]["vrr@0.05"] for n in below)
    loose = sizing.choose_num_tokens(cfg, tr, va, norm, discrete_dims=norm.discrete_dims, target_vrr=0.5)
    assert loose["num_tokens"] < k
    assert loose["target"] == {"vrr@0.02": 0.5, "vrr@0.05": 0.5, "source": "--target-vrr"}
    with pytest.raises(ValueError, match=r"target_vrr must be in \(0, 1\], got 1.5"):
        sizing.choose_num_tokens(cfg, tr, va, norm, target_vrr=1.5)


def test_the_vocabulary_is_the_smallest_that_comes_near_the_target_and_a_given_one_is_kept():
    """With vocab_sizes the choice tries the smaller vocabularies at the cap first and keeps the
    first whose linear start comes within VOCAB_PLATEAU of the target; with the cap too low for them the
    largest is kept; with none given the config's stands."""
    from catok.data.episodes import ChunkDataset, split_data
    from catok.train import fit_normalizer

    data = generate("joint", num_episodes=30, seed=1)
    split = split_data(data, 0.2, 0)
    norm = fit_normalizer(data, split.train, 0, max_levels=8)
    cfg, _ = _tiny_default(data.action_dim)
    tr, va = ChunkDataset(data, split.train, 20).chunks(), ChunkDataset(data, split.val, 20).chunks()
    kw = dict(discrete_dims=norm.discrete_dims, margin=0.1)
    chosen = sizing.choose_num_tokens(cfg, tr, va, norm, vocab_sizes=(4096, 256), **kw)
    small = chosen["vocabulary_candidates"][0]
    assert small["codebook_size"] == 256 and small["at_cap"]["num_tokens"] == chosen["search_range"][1]
    near = all(small["at_cap"][f"vrr@{s}"] >= chosen["target"][f"vrr@{s}"] - sizing.VOCAB_PLATEAU
               for s in sizing.SIGMAS)
    assert small["near_target"] == near
    assert chosen["codebook_size"] == (256 if near else 4096)
    if near:  # K is then chosen for 256 codes: the target, else the plateau at the cap
        cand = {c["num_tokens"]: c for c in chosen["candidates"]}
        goal = min(chosen["target"]["vrr@0.02"], small["at_cap"]["vrr@0.02"]) - sizing.PLATEAU
        assert cand[chosen["num_tokens"]]["vrr@0.02"] >= goal
        assert "256 codes: the smallest of [256, 4096]" in sizing.describe(chosen)
    # Two tokens of 8 bits cannot reach FAST: the smaller vocabulary is passed over for the larger.
    capped = sizing.choose_num_tokens(cfg, tr, va, norm, vocab_sizes=(256, 4096), max_tokens=3, **kw)
    assert capped["vocabulary_candidates"][0]["near_target"] is False
    assert capped["codebook_size"] == 4096 and "(256 do not)" in capped["vocabulary_reason"] or \
        "the largest" in capped["vocabulary_reason"]
    given = sizing.choose_num_tokens(cfg, tr, va, norm, vocab_sizes=None, **kw)
    assert given["codebook_size"] == cfg.quantizer.codebook_size and given["vocabulary_candidates"] == []
    assert given["vocabulary_reason"].endswith("as given")
    sized, _ = sizing.size_config(cfg, tr, va, norm, margin=0.1, vocab_sizes=(256,))
    assert sized.quantizer.codebook_size == 256
    with pytest.raises(ValueError, match=r"vocab_sizes must be codebook sizes >= 2, got \(1,\)"):
        sizing.choose_num_tokens(cfg, tr, va, norm, vocab_sizes=(1,), **kw)


def test_auto_needs_the_linear_code_path():
    cfg = get_preset("small").model
    with pytest.raises(ValueError, match="quantizer.kind='vq'"):
        sizing.size_config(cfg, np.zeros((4, 20, 4), np.float32), np.zeros((4, 20, 4), np.float32), None,
                           margin=0.1)


def test_train_auto_saves_the_choice_and_the_card_shows_it(tmp_path):
    from catok import CATokTokenizer
    from catok.card import model_card
    from catok.train import train

    data = generate("joint", num_episodes=20, seed=2)
    cfg, tcfg = _tiny_default(data.action_dim)
    tcfg = tcfg.replace(val_fraction=0.2)
    result = train(data, cfg, tcfg, tmp_path / "tok", progress=False, num_tokens="auto", target_vrr=0.8)
    saved = json.loads((tmp_path / "tok" / "sizing.json").read_text())
    assert saved["num_tokens"] == result.tokenizer.num_tokens == result.sizing["num_tokens"]
    tok = CATokTokenizer.from_pretrained(tmp_path / "tok")
    assert tok.num_tokens == saved["num_tokens"] and tok.sizing == saved
    card = model_card(tok)
    assert "## How K was chosen" in card and f"K={saved['num_tokens']} tokens per chunk" in card
    assert "a linear code" in card and "MMDiT encoder" not in card  # the default runs no encoder
    if tok.num_tokens > 8:  # the default's first 8 tokens are a code of their own
        assert tok.coarse_tokens == 8 and "the first 8 are a code of their own" in card
    again = tmp_path / "copy"
    tok.save_pretrained(again)
    assert json.loads((again / "sizing.json").read_text()) == saved
    # A K given explicitly overrides the preset's and writes no choice.
    fixed = train(data, cfg, tcfg, tmp_path / "k6", progress=False, num_tokens=6)
    assert fixed.tokenizer.num_tokens == 6 and fixed.sizing is None
    assert not (tmp_path / "k6" / "sizing.json").exists()


def test_bench_sizes_k_on_whole_training_episodes_never_the_held_out_ones():
    """catok bench chooses the default's K as catok train does, on held-out whole episodes: the
    sizing episodes are training episodes of the bench's split, disjoint from the rest, and their
    chunks are exactly those episodes' chunks."""
    from catok.bench.split import sizing_chunks, split_chunks
    from catok.data import ChunkDataset, split_data

    data = generate("joint", num_episodes=12, seed=0, mean_length=60)
    train, _, record = split_chunks(data, 20, 0.1, 0)
    sized_train, sized_val = sizing_chunks(data, 20, 0.1, 0)
    assert len(sized_train) + len(sized_val) == len(train)
    held_out = set(record["val_episode_ids"])
    split = split_data(data, 0.1, 0)
    ids = np.random.default_rng(1).permutation(split.train)
    val_ids = np.sort(ids[:1])
    assert not held_out & (set(sized_train.episodes.tolist()) | set(sized_val.episodes.tolist()))
    np.testing.assert_array_equal(sized_val.chunks(), ChunkDataset(data, val_ids, 20).chunks())
    one = generate("joint", num_episodes=2, seed=0, mean_length=60)  # one training episode: no split
    assert sizing_chunks(one, 20, 0.5, 0) is None


def test_folds_cover_every_episode_once_and_never_train_on_their_own():
    from catok.data import ChunkDataset

    data = generate("teleop", num_episodes=7, seed=3, mean_length=50)
    folds = sizing.episode_folds(data, np.arange(7), 20, seed=0)
    assert len(folds) == sizing.MAX_FOLDS
    everything = ChunkDataset(data, None, 20).chunks()
    pooled = np.concatenate([v for _, v in folds])
    assert len(pooled) == len(everything)  # every episode's chunks validate exactly once
    assert {c.tobytes() for c in pooled} == {c.tobytes() for c in everything}
    for tr, va in folds:  # no fold trains on a chunk it validates on
        assert not {c.tobytes() for c in tr} & {c.tobytes() for c in va}
        assert len(tr) + len(va) == len(everything)


def test_few_held_out_episodes_are_sized_by_cross_validation_and_many_are_not():
    """With one validation episode the choice pools the folds of all the episodes; the target is
    FAST's figure on that pool, and describe() says so. With enough held-out episodes the single
    split stands."""
    from catok.data import ChunkDataset
    from catok.train import fit_normalizer

    data = generate("joint", num_episodes=8, seed=4, mean_length=60)
    norm = fit_normalizer(data, np.arange(7), 0, max_levels=8)
    cfg, _ = _tiny_default(data.action_dim)
    train, val = ChunkDataset(data, np.arange(7), 20), ChunkDataset(data, np.array([7]), 20)
    _, choice = sizing.size_config(cfg, train, val, norm, margin=0.1, max_tokens=12)
    assert choice["folds"] == sizing.MAX_FOLDS
    assert choice["val_chunks"] == len(ChunkDataset(data, None, 20))
    assert "cross-validation folds" in sizing.describe(choice)
    folds = sizing.episode_folds(data, np.arange(8), 20)
    direct = sizing.choose_num_tokens(cfg, None, None, norm, folds=folds, discrete_dims=norm.discrete_dims,
                                      margin=0.1, max_tokens=12)
    assert direct["num_tokens"] == choice["num_tokens"] and direct["fast"] == choice["fast"]
    many = generate("joint", num_episodes=12, seed=4, mean_length=40)
    norm = fit_normalizer(many, np.arange(8), 0, max_levels=8)
    _, single = sizing.size_config(cfg, ChunkDataset(many, np.arange(8), 20),
                                   ChunkDataset(many, np.arange(8, 12), 20), norm, margin=0.1, max_tokens=12)
    assert single["folds"] == 1 and single["val_chunks"] == len(ChunkDataset(many, np.arange(8, 12), 20))
