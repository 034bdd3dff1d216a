"""`catok bench` end to end on the bundled MT10 data with tiny budgets, and its building blocks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from catok.baselines.oat import OATConfig, OATTrainConfig
from catok.bench import (
    CORRUPTIONS,
    TokenizerSpec,
    add_bench_parser,
    corrupt,
    parse_tokenizers,
    render,
    run_bench,
    split_chunks,
)
from catok.cli import main as cli_main
from catok.data import EpisodeData, load_data, split_episodes, write_npz

TINY_OAT = {"config": OATConfig(num_tokens=4, width=16, encoder_depth=1, decoder_depth=1, num_heads=2),
            "train_config": OATTrainConfig(batch_size=16)}


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    result = run_bench("metaworld-mt10", "bin,fast,oat,catok,catok-2=" + str(out / "saved" / "catok"),
                       out / "run", budget_minutes=5, steps=3, sweep_k=(4,), preset="tiny",
                       max_eval_chunks=192, max_corrupt_chunks=96, max_prefix_chunks=48, min_seconds=0.02,
                       tokenizer_kwargs={"oat": TINY_OAT}, save_tokenizers=out / "saved", plots=True,
                       encode_search=(2,))
    return result, out / "run"


def test_parse_tokenizers():
    specs = parse_tokenizers("bin, fast,catok-k8,catok-2h=runs/x", sweep_k=(8, 16, 32), base_k=16)
    assert [s.name for s in specs] == ["bin", "fast", "catok-k8", "catok-2h", "catok-k16", "catok-k32"]
    assert specs[2] == TokenizerSpec("catok-k8", "catok", None, 8)
    assert specs[3].folder == "runs/x" and specs[3].kind is None
    # with catok listed, K = base_k is the catok run itself
    assert [s.name for s in parse_tokenizers("catok", sweep_k=(16, 32), base_k=16)] == ["catok", "catok-k32"]
    with pytest.raises(ValueError, match="Did you mean 'fast'"):
        parse_tokenizers("fats")
    with pytest.raises(ValueError, match="unique"):
        parse_tokenizers("bin,bin")
    with pytest.raises(ValueError, match="NAME=FOLDER"):
        parse_tokenizers("catok=")


def test_corruptions_by_hand():
    rng = np.random.default_rng(0)
    seqs = [np.array([3, 1, 4, 1, 5]), np.array([9, 2])]
    drop = corrupt(seqs, "drop_last", 10, fixed_length=False, rng=rng)
    assert [s.tolist() for s in drop] == [[3, 1, 4, 1], [9]]
    fixed = corrupt(seqs, "drop_last", 10, fixed_length=True, rng=rng)
    assert all(len(a) == len(b) and (a[:-1] == b[:-1]).all() for a, b in zip(fixed, seqs, strict=True))
    rep = corrupt(seqs * 50, "replace_one", 10, fixed_length=True, rng=rng)
    assert all(int((a != b).sum()) == 1 for a, b in zip(rep, seqs * 50, strict=True))
    rnd = corrupt(seqs, "random", 10, fixed_length=False, rng=rng)
    assert [len(s) for s in rnd] == [5, 2] and all(((s >= 0) & (s < 10)).all() for s in rnd)
    assert seqs[0].tolist() == [3, 1, 4, 1, 5]  # inputs untouched


def test_bench_json_has_every_field(bench):
    result, out = bench
    on_disk = json.loads((out / "results.json").read_text())
    assert set(on_disk["tokenizers"]) == {"bin", "fast", "oat", "catok", "catok-k4", "catok-2",
                                          "catok+search2", "catok-k4+search2", "catok-2+search2"}
    for key in ("data", "machine", "split", "versions", "sweep"):
        assert key in on_disk
    assert "targets" not in on_disk  # the benchmark scripts judge targets; the library reports figures
    assert on_disk["machine"]["torch_threads"] >= 1 and on_disk["data"]["episodes"] == 200
    assert len(on_disk["machine"]["load_average_at_start"]) == 3  # the machine's load, start and end
    assert len(on_disk["machine"]["load_average_at_end"]) == 3
    for name, r in on_disk["tokenizers"].items():
        assert isinstance(r["tokens_per_chunk_mean"], float) and r["tokens_per_chunk_mean"] > 0, name
        assert isinstance(r["tokens_per_chunk_max"], int)
        for key in ("cr", "mse", "mae", "mse_raw", "vrr_x_cr"):
            assert isinstance(r[key], float) and r[key] >= 0, (name, key)
        assert set(r["vrr"]) == {"0.005", "0.01", "0.02", "0.05"}
        assert r["vrr_x_cr"] == pytest.approx(r["vrr"]["0.02"] * r["cr"])
        assert r["cr"] == pytest.approx(20 * 4 / r["tokens_per_chunk_mean"])
        for key in ("encode_chunks_per_s", "decode_chunks_per_s"):
            assert {"batch1", "batch256"} <= set(r[key]) and all(v > 0 for v in r[key].values())
        assert set(r["decodability"]) == set(CORRUPTIONS)
        if name != "fast":  # fixed-length ids always decode, whatever the corruption
            assert all(v == 1.0 for v in r["decodability"].values()), name
        assert set(r["decodability_detail"]) == {"strict", "relaxed"}
        assert {"fitted_here", "seconds", "steps"} <= set(r["fit"]) or not r["fit"]["fitted_here"]
    catok = on_disk["tokenizers"]["catok"]
    assert {"batch256_steps10", "batch1_steps10"} <= set(catok["decode_chunks_per_s"])
    assert catok["fit"]["steps"] == 3 and on_disk["tokenizers"]["oat"]["fit"]["steps"] == 3
    assert set(catok["by_decode_steps"]) == {"1", "10"}
    for n in ("oat", "catok"):
        pr = on_disk["tokenizers"][n]["prefix"]
        assert pr["k"][0] == 0 and pr["k"][-1] == on_disk["tokenizers"][n]["num_tokens_max"]
    # the loaded catok-2 was trained by this run's catok (same budget and preset): it joins the sweep
    assert sorted((r["num_tokens"], r["name"]) for r in on_disk["sweep"]) == [
        (4, "catok-k4"), (8, "catok"), (8, "catok-2")]
    for f in ("results.md", "vrr_sigma.png", "vrr_x_cr.png", "tokens_vs_vrr.png", "throughput.png",
              "decodability.png", "prefix.png", "sweep.png"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    md = (out / "results.md").read_text()
    assert "metaworld-mt10" in md and "Loaded, not trained in this run" in md
    # where the errors sit: every held-out chunk in one group, the groups' misses adding up
    for name, r in on_disk["tokenizers"].items():
        eb = r["error_breakdown"]
        assert eb["chunks"] == 192 and eb["vrr"] == pytest.approx(r["vrr"]["0.02"]), name
        assert sum(g["chunks"] for g in eb["groups"].values()) == 192, name
        if eb["vrr"] < 1:
            assert sum(g["share_of_misses"] for g in eb["groups"].values()) == pytest.approx(1.0), name
    assert "## Where the errors sit" in md


def test_bench_numbers_are_sane(bench):
    toks = bench[0]["tokenizers"]
    assert toks["bin"]["mse"] <= (1 / 256) ** 2 + 1e-12  # within half a bin, in the shared units
    assert toks["bin"]["tokens_per_chunk_mean"] == 80 and toks["bin"]["vrr"]["0.005"] == 1.0
    fast = toks["fast"]
    assert fast["tokens_per_chunk_mean"] < 80
    assert fast["tokens_per_chunk_max"] >= fast["tokens_per_chunk_mean"]
    assert fast["decodability"]["drop_last"] < 1.0 and fast["decodability"]["random"] < 1.0
    assert fast["decodability_relaxed"]["drop_last"] == 1.0  # relaxed pads instead of failing
    for name in ("catok", "catok-k4", "oat", "bin"):
        assert toks[name]["decodability"] == {k: 1.0 for k in CORRUPTIONS}, name
        assert toks[name]["decodability_relaxed"] == {k: 1.0 for k in CORRUPTIONS}, name


def test_loaded_entry(bench):
    """``catok-2=FOLDER`` reloads the catok tokenizer the same run saved: identical numbers."""
    toks = bench[0]["tokenizers"]
    assert toks["catok-2"]["fit"]["fitted_here"] is False and toks["catok-2"]["fit"]["fit"]["steps"] == 3
    for key in ("mse", "vrr", "tokens_per_chunk_mean", "decodability"):
        assert toks["catok-2"][key] == toks["catok"][key], key


def test_render_rewrites_report_from_json(bench):
    out = bench[1]
    (out / "results.md").unlink()
    (out / "sweep.png").unlink()
    again = render(out)
    assert again["tokenizers"]["fast"]["mse"] == bench[0]["tokenizers"]["fast"]["mse"]
    assert (out / "sweep.png").is_file() and "## Token-budget sweep" in (out / "results.md").read_text()


def test_cli_parser():
    import argparse

    p = argparse.ArgumentParser()
    add_bench_parser(p.add_subparsers(dest="command"))
    args = p.parse_args(["bench", "--data", "metaworld-mt10", "--out", "x", "--sweep-k", "8,32"])
    assert args.tokenizers == "bin,fast,oat,catok" and args.budget_minutes == 4.0 and args.sweep_k == "8,32"
    assert args.fn.__name__ == "cmd_bench"


def test_encode_search_entry_scores_the_same_weights_and_never_worse(bench):
    result, _ = bench
    toks = result["tokenizers"]
    plain, searched = toks["catok"], toks["catok+search2"]
    assert searched["encode_search"] == {"candidates": 2, "sweeps": 1, "of": "catok"}
    assert searched["fit"] == plain["fit"]  # no second training
    assert "catok-2+search2" in toks and "fast+search2" not in toks  # every CATok entry, no baseline
    assert searched["mse"] <= plain["mse"] * (1 + 1e-6)
    assert searched["tokens_per_chunk_mean"] == plain["tokens_per_chunk_mean"]



def test_the_suite_script_judges_the_targets_of_a_bench_result(bench, benchmark_script):
    """benchmarks/suite.py judges the default's entry against FAST by the rules it states."""
    result, _ = bench
    targets = {t["target"]: t for t in benchmark_script("suite").check_targets(result)}
    r, fast = result["tokenizers"]["catok"], result["tokenizers"]["fast"]
    first = targets["VRR@0.02 and VRR@0.05 >= FAST's with fewer tokens than FAST's mean"]
    v, fv = r["vrr"], fast["vrr"]
    assert first["met"] == (v["0.02"] >= fv["0.02"] and v["0.05"] >= fv["0.05"]
                            and r["tokens_per_chunk_mean"] < fast["tokens_per_chunk_mean"])
    p99 = [t["error_breakdown"]["error_quantiles"]["0.99"] for t in (r, fast)]
    assert targets["99th-percentile chunk error <= FAST's"]["met"] == (p99[0] <= p99[1])
    assert targets["decodes 100% of corrupted sequences"]["met"]  # fixed-length CATok decodes every one
    assert all(t["tokenizer"] == "catok" for t in targets.values())


def test_bench_holds_out_the_episodes_train_holds_out_on_a_mixture(tmp_path):
    rng = np.random.default_rng(0)
    for name, episodes in (("a", 12), ("b", 7)):
        acts = np.cumsum(rng.normal(0, 0.05, (episodes * 30, 4)), axis=0).astype(np.float32)
        write_npz(tmp_path / f"{name}.npz", EpisodeData(acts, np.arange(1, episodes + 1) * 30))
    spec = f"{tmp_path}/a.npz:1,{tmp_path}/b.npz:1"
    out = tmp_path / "tok"
    argv = ["train", "--data", spec, "--preset", "tiny", "--steps", "2", "--no-eval", "--no-progress"]
    assert cli_main([*argv, "--out", str(out)]) == 0
    trained = json.loads((out / "split.json").read_text())
    data = load_data(spec)
    _, _, split = split_chunks(data, 20, val_fraction=0.1, seed=trained["seed"])
    assert split["val_episode_ids"] == trained["val"] and split["by_source"]
    assert set(data.episode_source[trained["val"]].tolist()) == {0, 1}  # each source holds out episodes
    # a split that ignores the sources holds out other episodes here: the test can tell them apart
    assert split_episodes(data.num_episodes, 0.1, trained["seed"])[1].tolist() != trained["val"]


def test_bench_says_plainly_when_a_learned_tokenizer_is_worse_than_fast():
    from catok.bench.report import fidelity_verdicts

    def entry(vrr, mse, tokens):
        return {"vrr": {"0.02": vrr}, "mse": mse, "tokens_per_chunk_mean": tokens}

    result = {"tokenizers": {"fast": entry(0.99, 3e-4, 17.7), "catok": entry(0.62, 5e-3, 16.0),
                             "oat": entry(0.995, 2e-4, 8.0), "bin": entry(0.5, 1e-2, 80.0)}}
    verdicts = fidelity_verdicts(result)
    assert len(verdicts) == 1  # oat is better than FAST, bin is not learned
    assert verdicts[0].startswith("catok reconstructs worse than FAST") and "0.620" in verdicts[0]
    assert "0.990" in verdicts[0]
    del result["tokenizers"]["fast"]
    assert fidelity_verdicts(result) == []


def test_budget_line_says_when_no_learned_tokenizer_was_trained_here():
    from catok.bench.report import _trained_here

    loaded = {"fit": {"fitted_here": False}, "variant": "catok"}
    fitted = {"fit": {"fitted_here": True}, "variant": "catok"}
    fast = {"fit": {"fitted_here": True}, "variant": "fast"}
    assert not _trained_here({"tokenizers": {"fast": fast, "catok": loaded}})
    assert _trained_here({"tokenizers": {"fast": fast, "catok": loaded, "oat": {**fitted, "variant": "oat"}}})


def test_bench_report_of_loaded_tokenizers_names_no_training_budget(bench):
    from catok.bench.report import results_markdown

    result, _ = bench
    text = results_markdown(result)
    assert "wall-clock minutes per learned tokenizer" in text  # catok, oat, catok-k4 trained here
    only_loaded = {**result, "tokenizers": {k: v for k, v in result["tokenizers"].items()
                                            if k in ("fast", "catok-2")}}
    assert "no learned tokenizer was trained in this run" in results_markdown(only_loaded)


def test_bench_codebook_size_auto_sizes_the_vocabulary_and_a_bad_one_is_refused():
    """`catok bench` fits the default with its vocabulary chosen with K (as `catok train`); an
    integer sets it; anything else is refused, named."""
    from catok import sizing
    from catok.bench.fit import build_and_fit
    from catok.bench.split import sizing_chunks
    from catok.data import ChunkDataset
    from catok.data.synthetic import generate

    data = generate("joint", num_episodes=16, seed=5, mean_length=60)
    chunks = ChunkDataset(data, None, 20).chunks()
    spec = TokenizerSpec("catok", "catok")
    tok, record = build_and_fit(spec, 20, data.action_dim, chunks, budget_seconds=None, steps=2, seed=0,
                                preset=None, sizing=sizing_chunks(data, 20, 0.1, 0))  # the default
    assert record["sizing"]["codebook_size"] == tok.vocab_size in sizing.VOCAB_SIZES
    assert len(record["sizing"]["vocabulary_candidates"]) >= 1  # 256 was tried at the cap
    tok, record = build_and_fit(spec, 20, data.action_dim, chunks, budget_seconds=None, steps=2, seed=0,
                                preset=None, sizing=sizing_chunks(data, 20, 0.1, 0), codebook_size=512)
    assert tok.vocab_size == record["sizing"]["codebook_size"] == 512
    with pytest.raises(ValueError, match=r"codebook_size must be an integer >= 2 or 'auto', got 'many'"):
        build_and_fit(spec, 20, data.action_dim, chunks, budget_seconds=None, steps=2, seed=0, preset=None,
                      codebook_size="many")
