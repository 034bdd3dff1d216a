"""CATokProcessor: AutoProcessor loading (fresh interpreter, bit for bit), the three load paths, the
FAST-style calls and their errors, the out-of-range check, the model card, shipped tokenizers by
name, and the one calling convention shared by bin / fast / oat / catok."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

import catok.pretrained
from catok.baselines import load_tokenizer, make_tokenizer
from catok.card import model_card, write_model_card
from catok.data.episodes import ChunkDataset
from catok.evaluate import evaluate_tokenizer, format_report
from catok.interface import UndecodableTokensError
from catok.normalize import QuantileNormalizer
from catok.presets import get_preset
from catok.processor import ActionRangeWarning, CATokProcessor
from catok.tokenizer import CATokTokenizer

H, D, K, V = 20, 4, 8, 256  # the tiny preset


@pytest.fixture(scope="module")
def hf_modules(tmp_path_factory):
    """transformers copies remote-code modules into HF_MODULES_CACHE: keep them out of the home folder."""
    from transformers import dynamic_module_utils

    old = dynamic_module_utils.HF_MODULES_CACHE
    dynamic_module_utils.HF_MODULES_CACHE = str(tmp_path_factory.mktemp("hf_modules"))
    yield dynamic_module_utils.HF_MODULES_CACHE
    dynamic_module_utils.HF_MODULES_CACHE = old


@pytest.fixture(scope="module")
def tok(tiny_trained):
    return tiny_trained.tokenizer


@pytest.fixture(scope="module")
def chunks(mt10, tiny_trained):
    """(32, H, D) held-out raw chunks of the bundled data."""
    ds = ChunkDataset(mt10, np.asarray(tiny_trained.split["val"]), H, 5)
    return ds.chunks()[:32].astype(np.float32)


@pytest.fixture(scope="module")
def folder(tok, tmp_path_factory):
    return CATokProcessor(tok).save_pretrained(
        tmp_path_factory.mktemp("proc") / "tiny-catok",
        data="metaworld-mt10",
        command="catok train --preset tiny",
    )


@pytest.fixture(scope="module")
def proc(folder):
    return CATokProcessor.from_pretrained(folder)


# ---- loading -------------------------------------------------------------------------------------
def test_autoprocessor_in_a_fresh_interpreter_is_bit_exact(folder, chunks, tmp_path):
    np.save(tmp_path / "x.npy", chunks)
    script = f"""
import sys
import numpy as np
from transformers import AutoProcessor
proc = AutoProcessor.from_pretrained({str(folder)!r}, trust_remote_code=True)
x = np.load({str(tmp_path / "x.npy")!r})
ids = proc(x)
assert isinstance(ids, list) and all(isinstance(i, int) for row in ids for i in row)
out = proc.decode(ids, time_horizon=20, action_dim=4)
np.savez({str(tmp_path / "out.npz")!r}, ids=np.asarray(ids), chunks=out)
print(type(proc).__name__, any(m.endswith(".processing_catok") for m in sys.modules))
"""
    env = {
        **os.environ,
        "HF_MODULES_CACHE": str(tmp_path / "modules"),
        "HF_HUB_OFFLINE": "1",
        "OMP_NUM_THREADS": "1",
    }
    run = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.split() == ["CATokProcessor", "True"]  # loaded through the folder's processing_catok.py
    out = np.load(tmp_path / "out.npz")
    ref = CATokTokenizer.from_pretrained(folder)
    expected = ref.encode(chunks)
    np.testing.assert_array_equal(out["ids"], expected)
    np.testing.assert_array_equal(out["chunks"], ref.decode(expected))


def test_three_load_paths_agree(folder, tok, chunks, hf_modules):
    from transformers import AutoProcessor

    files = sorted(p.name for p in folder.iterdir())
    assert files == [
        "README.md",
        "config.json",
        "model.safetensors",
        "normalizer.json",
        "processing_catok.py",
        "processor_config.json",
    ]
    cfg = json.loads((folder / "processor_config.json").read_text())
    assert cfg["auto_map"] == {"AutoProcessor": "processing_catok.CATokProcessor"}
    assert cfg["processor_class"] == "CATokProcessor"
    auto = AutoProcessor.from_pretrained(str(folder), trust_remote_code=True)
    plain = CATokProcessor.from_pretrained(folder)
    alone = CATokTokenizer.from_pretrained(folder)
    expected = tok.encode(chunks)
    for p in (auto, plain):
        assert np.array_equal(np.asarray(p(chunks)), expected)
        np.testing.assert_array_equal(p.decode(expected), tok.decode(expected))
    np.testing.assert_array_equal(alone.encode(chunks), expected)
    for a, b in zip(alone.model.state_dict().values(), tok.model.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_missing_and_corrupt_folders(folder, tmp_path, hf_modules):
    from transformers import AutoProcessor

    with pytest.raises(FileNotFoundError, match="does not exist"):
        CATokProcessor.from_pretrained(tmp_path / "nope")
    broken = CATokProcessor.from_pretrained(folder).save_pretrained(tmp_path / "broken")
    (broken / "model.safetensors").unlink()
    for load in (
        CATokProcessor.from_pretrained,
        lambda p: AutoProcessor.from_pretrained(str(p), trust_remote_code=True),
    ):
        with pytest.raises(FileNotFoundError, match=r"missing \['model.safetensors'\]"):
            load(broken)
    broken = CATokProcessor.from_pretrained(folder).save_pretrained(tmp_path / "broken")
    (broken / "model.safetensors").write_bytes((broken / "model.safetensors").read_bytes()[:100])
    with pytest.raises(ValueError, match="corrupted"):
        CATokProcessor.from_pretrained(broken)
    broken = CATokProcessor.from_pretrained(folder).save_pretrained(tmp_path / "broken")
    (broken / "processor_config.json").write_text("{not json")
    with pytest.raises(ValueError, match="processor_config.json is not valid JSON"):
        CATokProcessor.from_pretrained(broken)
    with pytest.raises(OSError, match="not a valid JSON"):  # transformers reads it first
        AutoProcessor.from_pretrained(str(broken), trust_remote_code=True)
    (broken / "processor_config.json").write_text('{"out_of_range": "sometimes"}')
    with pytest.raises(ValueError, match="out_of_range must be one of"):
        CATokProcessor.from_pretrained(broken)
    with pytest.raises(TypeError, match="unexpected keyword arguments"):
        CATokProcessor.from_pretrained(folder, nonsense=1)


# ---- calls ---------------------------------------------------------------------------------------
def test_encode_outputs_follow_fast(proc, tok, chunks):
    expected = tok.encode(chunks)  # (B, K)
    ids = proc(chunks)
    assert isinstance(ids, list) and len(ids) == len(chunks) and all(len(row) == K for row in ids)
    assert all(type(i) is int for row in ids for i in row)
    assert ids == expected.tolist()
    assert proc(chunks[0]) == [expected[0].tolist()]  # one [H, D] chunk is a batch of one
    assert proc(torch.from_numpy(chunks)) == ids
    arr, ten = proc(chunks, return_tensors="np"), proc(chunks, return_tensors="pt")
    assert arr.dtype == np.int64 and arr.shape == (32, K) and np.array_equal(arr, expected)
    assert ten.dtype == torch.int64 and torch.equal(ten, torch.from_numpy(expected))
    with pytest.raises(ValueError, match="return_tensors must be one of"):
        proc(chunks, return_tensors="tf")


def test_decode_takes_every_container_and_returns_a_batch(proc, tok, chunks):
    ids = tok.encode(chunks)
    expected = tok.decode(ids)  # (B, H, D)
    for given in (ids, ids.tolist(), torch.from_numpy(ids), [list(r) for r in ids], tuple(map(tuple, ids))):
        out = proc.decode(given, time_horizon=H, action_dim=D)
        assert isinstance(out, np.ndarray) and out.dtype == np.float32 and out.shape == (32, H, D)
        np.testing.assert_array_equal(out, expected)
    one = tok.decode(ids[:1])  # (1, H, D)
    np.testing.assert_array_equal(proc.decode(ids[0].tolist()), one)  # one sequence: a batch of one
    np.testing.assert_array_equal(proc.decode(torch.from_numpy(ids[0])), one)
    assert proc.time_horizon == H and proc.action_dim == D and proc.vocab_size == V and proc.num_tokens == K


def test_every_in_range_sequence_decodes(proc):
    rng = np.random.default_rng(0)
    ids = np.concatenate([rng.integers(0, V, (64, K)), np.zeros((1, K), int), np.full((1, K), V - 1)])
    out = proc.decode(ids)
    assert out.shape == (66, H, D) and np.isfinite(out).all()
    assert not np.array_equal(out[-1], out[-2])  # different ids, different chunks (no zeros fallback)


def test_bad_inputs_name_the_problem(proc, chunks):
    ids = proc(chunks[:2], return_tensors="np")
    with pytest.raises(ValueError, match="horizon 10 .* expects horizon 20"):
        proc(chunks[:, :10])
    with pytest.raises(ValueError, match="action dim 3 .* action dim 4"):
        proc(chunks[..., :3])
    bad = chunks[:2].copy()
    bad[1, 5, 2] = np.nan
    with pytest.raises(ValueError, match="NaN/inf value.*chunk 1, timestep 5, dim 2"):
        proc(bad)
    with pytest.raises(ValueError, match="time_horizon=10 does not match .* time_horizon=20"):
        proc.decode(ids, time_horizon=10, action_dim=D)
    with pytest.raises(ValueError, match="action_dim=7 does not match .* action_dim=4"):
        proc.decode(ids, action_dim=7)
    high = ids.copy()
    high[1, 3] = V
    with pytest.raises(ValueError, match=r"token id 256 at sequence 1, position 3 is outside \[0, 256\)"):
        proc.decode(high)
    with pytest.raises(ValueError, match="outside"):
        proc.decode([[-1] * K])
    with pytest.raises(ValueError, match="token sequence 1 has 7 ids; this tokenizer's chunks are K=8"):
        proc.decode([ids[0].tolist(), ids[1, :7].tolist()])
    with pytest.raises(ValueError, match="expected 8 tokens per chunk, got 9"):
        proc.decode(np.zeros((2, 9), np.int64))
    with pytest.raises(TypeError, match="integer ids"):
        proc.decode(ids.astype(np.float32))
    with pytest.raises(ValueError, match="empty batch"):
        proc.decode([])


# ---- out of range --------------------------------------------------------------------------------
def _with_normalized(proc, chunks, dim: int, z: float) -> np.ndarray:
    """chunks with one value of ``dim`` set to normalized value z (raw units)."""
    norm = proc.tokenizer.normalizer
    lo, hi = float(norm.q_low[dim]), float(norm.q_high[dim])
    x = chunks[:4].copy()
    x[2, 7, dim] = (hi + lo) / 2 + z * (hi - lo) / 2
    return x


def test_out_of_range_warns_errors_or_is_ignored(proc, tok, chunks, folder, tmp_path):
    inside = _with_normalized(proc, chunks, 2, 1.4)  # beyond q99 but within the 0.5 tolerance
    far = _with_normalized(proc, chunks, 2, 1.8)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ActionRangeWarning)
        assert proc(inside) == tok.encode(inside).tolist()
    with pytest.warns(ActionRangeWarning, match=r"dim 2 reaches .* \(0\.8 in normalized units\)") as rec:
        ids = proc(far)
    assert "dim 0" not in str(rec[0].message) and "range_tolerance=0.5" in str(rec[0].message)
    assert ids == tok.encode(far).tolist()  # still tokenized (clipped), same ids as the tokenizer
    with pytest.raises(ValueError, match="dim 2 reaches"):
        proc(far, out_of_range="error")
    with warnings.catch_warnings():
        warnings.simplefilter("error", ActionRangeWarning)
        proc(far, out_of_range="ignore")
    strict = CATokProcessor.from_pretrained(folder, out_of_range="error", range_tolerance=1.0)
    proc_ok = strict(far)  # 0.8 < 1.0
    assert proc_ok == ids
    with pytest.raises(ValueError, match="dim 1 reaches"):
        strict(_with_normalized(proc, chunks, 1, -2.5))
    again = CATokProcessor.from_pretrained(strict.save_pretrained(tmp_path / "strict"))
    assert again.out_of_range == "error" and again.range_tolerance == 1.0
    with pytest.raises(ValueError, match="range_tolerance must be a number >= 0"):
        CATokProcessor(tok, range_tolerance=-1)


# ---- model card ----------------------------------------------------------------------------------
def test_model_card_and_metrics(tok, chunks, folder, tmp_path):
    card = (folder / "README.md").read_text()
    assert card.startswith("---\nlibrary_name: catok\n")
    front = card.split("---")[1]
    assert "tags:" in front and "- action-tokenizer" in front and "- catok" in front
    for line in (
        "| horizon H (actions per chunk) | 20 |",
        "| action dims D | 4 |",
        "| tokens per chunk K | 8 |",
        "| vocabulary \\|C\\| | 256 |",
        "| compression rate CR = H x D / K | 10.00 |",
    ):
        assert line in card
    assert "`metaworld-mt10`" in card and "catok train --preset tiny" in card
    assert "Not recorded: no evaluation report" in card  # no eval.json was given
    assert 'AutoProcessor.from_pretrained("path/to/this/folder", trust_remote_code=True)' in card
    assert "time_horizon=20, action_dim=4" in card

    report = evaluate_tokenizer(tok, chunks, measure_speed=False)
    eb = report["error_breakdown"]  # where the misses sit, on the same chunks as the VRR
    assert eb["vrr"] == pytest.approx(report["vrr"]["0.02"])
    assert sum(g["chunks"] for g in eb["groups"].values()) == len(chunks)
    if eb["vrr"] < 1:
        assert "misses of VRR@0.02 by chunk group: " in format_report(report)
    pc = report["prefix"]  # 1-step decoding of every prefix, k = 1..K
    assert len(pc["mse"]) == K and pc["mse"][-1] == pytest.approx(report["mse"], rel=1e-5)
    assert pc["falls_with_every_token"] == all(b < a for a, b in zip(pc["mse"], pc["mse"][1:]))
    assert "prefix (1 step) MSE: k=1 " in format_report(report)
    report["data"] = "metaworld-mt10"
    run = tok.save_pretrained(tmp_path / "run")
    (run / "eval.json").write_text(json.dumps(report))  # as `catok train` leaves it next to the tokenizer
    proc = CATokProcessor.from_pretrained(run)
    assert proc.metrics == report
    out = proc.save_pretrained(tmp_path / "shipped", command="bash scripts/train_shipped.sh tiny x")
    card = (out / "README.md").read_text()
    assert json.loads((out / "eval.json").read_text()) == report
    assert "Not recorded: no evaluation report" not in card
    assert (
        "| decode steps | MSE | MAE | MSE (raw units) | VRR@0.005 | VRR@0.01 | VRR@0.02 | VRR@0.05 |" in card
    )
    row = next(line for line in card.splitlines() if line.startswith("| 1 |"))
    assert f"{report['steps1']['mse']:.5g}" in row and f"{report['steps1']['vrr']['0.02']:.3g}" in row
    assert any(line.startswith("| 10 |") for line in card.splitlines())
    assert f"CR = {report['cr']:.4g}" in card and "codes used" in card
    assert "`metaworld-mt10`" in card  # the training data read off the report
    # provenance survives a reload and a second save
    again = CATokProcessor.from_pretrained(out).save_pretrained(tmp_path / "again")
    assert (again / "README.md").read_text().replace("# again", "# shipped") == card
    # the trainer's entry point: a card for a plain tokenizer folder, metrics picked up from eval.json
    path = write_model_card(run, tok, command="catok train ...")
    assert "VRR@0.02" in path.read_text() and "catok train ..." in path.read_text()
    assert "Not recorded." in model_card(tok)  # no data, no command


# ---- by name -------------------------------------------------------------------------------------
def test_shipped_tokenizers_by_name(folder, tok, chunks, tmp_path, monkeypatch):
    shipped = tmp_path / "pretrained"
    CATokProcessor.from_pretrained(folder).save_pretrained(shipped / "mini-mt10")
    (shipped / "not-a-tokenizer").mkdir()
    monkeypatch.setattr(catok.pretrained, "PRETRAINED_DIR", shipped)
    monkeypatch.chdir(tmp_path)  # no folder named like the shipped one here
    assert catok.pretrained.shipped_names() == ["mini-mt10"]
    np.testing.assert_array_equal(
        CATokTokenizer.from_pretrained("mini-mt10").encode(chunks), tok.encode(chunks)
    )
    assert CATokProcessor.from_pretrained("mini-mt10")(chunks) == tok.encode(chunks).tolist()
    assert load_tokenizer("mini-mt10")(chunks) == tok.encode(chunks).tolist()
    with pytest.raises(FileNotFoundError, match=r"Did you mean 'mini-mt10'\? Shipped tokenizers: mini-mt10"):
        CATokTokenizer.from_pretrained("mini-mt1")
    with pytest.raises(FileNotFoundError, match="Did you mean 'mini-mt10'"):
        CATokProcessor.from_pretrained("mini_mt10")
    monkeypatch.setattr(catok.pretrained, "PRETRAINED_DIR", tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="No tokenizers are shipped"):
        CATokTokenizer.from_pretrained("mini-mt10")


# ---- one calling convention ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def every_tokenizer(tok, mt10):
    train = ChunkDataset(mt10, None, H, 10).chunks()
    return {
        "bin": make_tokenizer("bin", H, D).fit(train),
        "fast": make_tokenizer("fast", H, D).fit(train),
        "oat": make_tokenizer("oat", H, D).fit(train, steps=3),
        "catok": tok,
        "processor": CATokProcessor(tok),
    }


def test_one_loop_compares_every_tokenizer(every_tokenizer, chunks):
    for name, t in every_tokenizer.items():
        ids = t(chunks)
        assert isinstance(ids, list) and len(ids) == len(chunks), name
        assert all(type(i) is int and 0 <= i < t.vocab_size for row in ids for i in row), name
        rec = t.decode(ids, time_horizon=H, action_dim=D)
        assert rec.shape == (len(chunks), H, D) and np.isfinite(rec).all(), name
        if name in ("bin", "fast"):  # no training: close reconstructions
            assert np.abs(rec - chunks).mean() < 0.02, name
        with pytest.raises(ValueError, match="time_horizon=10 does not match .* time_horizon=20"):
            t.decode(ids, time_horizon=10)
        with pytest.raises(ValueError, match="action_dim=5 does not match"):
            t.decode(ids, action_dim=5)
        if name != "fast":
            arr = t(chunks, return_tensors="np")
            assert arr.dtype == np.int64 and arr.shape == (len(chunks), t.num_tokens) and arr.tolist() == ids
            assert torch.equal(t(chunks, return_tensors="pt"), torch.from_numpy(arr))
    fast, bin_tok = every_tokenizer["fast"], every_tokenizer["bin"]
    assert len({len(row) for row in fast(chunks)}) > 1  # variable length
    with pytest.raises(ValueError, match="needs fixed-length ids"):
        fast(chunks, return_tensors="np")
    np.testing.assert_array_equal(np.asarray(bin_tok(chunks)), bin_tok.encode(chunks))
    cat, proc = every_tokenizer["catok"], every_tokenizer["processor"]
    assert cat(chunks) == proc(chunks)
    np.testing.assert_array_equal(cat.decode(cat(chunks)), proc.decode(proc(chunks)))


def test_undecodable_fast_sequences_raise_instead_of_zeros(every_tokenizer, chunks, tmp_path, hf_modules):
    from transformers import AutoProcessor

    fast = every_tokenizer["fast"]
    ids = fast(chunks[:6])
    broken = [row[:-1] if b in (1, 4) else row for b, row in enumerate(ids)]
    with pytest.raises(
        UndecodableTokensError, match=r"2 of 6 fast id sequences .*sequence 1, 4.*80 DCT"
    ) as e:
        fast.decode(broken, time_horizon=H, action_dim=D)
    assert e.value.indices == [1, 4]
    out = fast.decode_with_validity(broken)
    assert out.valid.tolist() == [True, False, True, True, False, True]
    assert fast.decode(broken, mode="relaxed").shape == (6, H, D)
    # the same through a processor folder and AutoProcessor
    folder = CATokProcessor(fast).save_pretrained(tmp_path / "fast")
    proc = AutoProcessor.from_pretrained(str(folder), trust_remote_code=True)
    assert proc(chunks[:6]) == ids
    np.testing.assert_array_equal(proc.decode(ids, time_horizon=H, action_dim=D), fast.decode(ids))
    with pytest.raises(UndecodableTokensError, match="sequence 1, 4"):
        proc.decode(broken)
    assert proc.decode(ids[2]).shape == (1, H, D)  # one sequence: a batch of one
    assert "variable, at most" in (folder / "README.md").read_text()


def test_encode_time_search_through_the_processor(proc, tok, chunks):
    ids = proc(chunks[:6], return_tensors="np", search=2)
    np.testing.assert_array_equal(ids, tok.encode(chunks[:6], search=2))
    plain = proc(chunks[:6], return_tensors="np")
    norm = tok.normalizer.normalize(torch.as_tensor(chunks[:6], dtype=torch.float32))
    err = {k: ((tok.decode_normalized(torch.as_tensor(v)) - norm) ** 2).sum(dim=(1, 2)) for k, v in
           (("plain", plain), ("search", ids))}
    assert (err["search"] <= err["plain"] + 1e-6).all()
    with pytest.raises(ValueError, match="search must be 0 .* got 1"):
        proc(chunks[:2], search=1)


def test_model_card_names_the_quantizer_and_the_linear_read():
    rows = np.random.default_rng(0).uniform(-1, 1, (64, 4)).astype(np.float32)
    rvq = CATokTokenizer(get_preset("small-rvq").model, QuantileNormalizer.fit(rows))
    card = model_card(rvq)
    assert "| quantizer | residual across the tokens: 8 latent(s) x 2 stages of scalar digits |" in card
    assert "| FSQ levels | 8 x 8 x 8 x 8 |" in card
    assert "conditional annealing on, linear read of the tokens |" in card
    plain = model_card(CATokTokenizer(get_preset("small").model, QuantileNormalizer.fit(rows)))
    assert "residual across" not in plain and "linear read" not in plain


def test_catok_processor_is_exported_from_the_package_top():
    import catok
    import catok.processor

    assert catok.CATokProcessor is catok.processor.CATokProcessor and "CATokProcessor" in catok.__all__
    with pytest.raises(AttributeError, match="no attribute 'CATokProcesor'"):
        catok.CATokProcesor  # noqa: B018


def test_shipped_ids_match_the_golden_file():
    """The same folders give bit-identical ids under transformers 4.57 / torch 2.10 (LeRobot's
    environment) and transformers 5 / torch 2.13: both run this test against one file."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parent / "golden" / "make_shipped_ids.py"
    spec = importlib.util.spec_from_file_location("make_shipped_ids", path)
    golden = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(golden)
    want = json.loads(golden.GOLDEN_PATH.read_text())["ids"]
    got = golden.shipped_ids()
    assert set(got) == set(want) and len(want) == 4
    for name in want:
        assert got[name] == want[name], f"{name}: ids differ from tests/golden/shipped_ids.json"


def test_fit_trains_a_processor_from_chunks_like_fast(chunks, tmp_path, mt10, folder, hf_modules):
    from transformers import AutoProcessor

    train_chunks = ChunkDataset(mt10, None, H, 7).chunks()[:400]
    base = AutoProcessor.from_pretrained(str(folder), trust_remote_code=True)  # a FAST script's call
    proc = base.fit(list(train_chunks), time_horizon=H, action_dim=D, preset="tiny", steps=4,
                    progress=False, out_dir=tmp_path / "run", scale=10.0)  # FAST's scale: ignored
    assert type(proc) is CATokProcessor and proc.tokenizer is not base.tokenizer
    assert (proc.time_horizon, proc.action_dim, proc.num_tokens, proc.vocab_size) == (H, D, K, V)
    assert proc.metrics["data"] == "40 held-out chunks of the 400 given to fit"
    assert "steps=4" in proc.training_command and "preset='tiny'" in proc.training_command
    ids = proc(chunks[:5], return_tensors="np")
    assert ids.shape == (5, K) and proc.decode(ids).shape == (5, H, D)
    again = CATokProcessor.from_pretrained(proc.save_pretrained(tmp_path / "fitted"))
    np.testing.assert_array_equal(again(chunks[:5], return_tensors="np"), ids)
    assert again.metrics["mse"] == pytest.approx(proc.metrics["mse"])
    wider = CATokProcessor.fit(train_chunks, time_horizon=H, action_dim=D, preset="tiny", steps=400,
                               budget_minutes=1e-4, num_tokens=4, vocab_size=64, progress=False)
    assert (wider.num_tokens, wider.vocab_size) == (4, 64)
    assert "steps=400" not in wider.training_command  # the time budget stopped it first
    with pytest.raises(ValueError, match=r"action_dim=4\), got an array of shape \(400, 20, 3\)"):
        CATokProcessor.fit(train_chunks[..., :3], time_horizon=H, action_dim=D)
