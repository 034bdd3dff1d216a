"""Chunking and padding, the episode split, mixtures (spec syntax, dim mapping, sampling ratios),
lazy array-likes, data info and the bad inputs that are not specific to one format."""

from __future__ import annotations

import numpy as np
import pytest

from catok.cli import main as cli_main
from catok.data import formats, load_data
from catok.data.episodes import (
    BlockCache,
    ChunkDataset,
    ColumnSelect,
    ConcatRows,
    EpisodeData,
    add_training_episodes,
    split_data,
    split_episodes,
)
from catok.data.info import format_info, summarize
from catok.data.npz import write_npz
from catok.data.spec import SourceSpec, parse_spec


def make(lengths, dim=3, seed=0, source="<memory>") -> EpisodeData:
    rng = np.random.default_rng(seed)
    actions = rng.normal(size=(sum(lengths), dim)).astype(np.float32)
    return EpisodeData(actions, np.cumsum(lengths), source=source)


# ---- chunking and padding ----------------------------------------------------------------------------


def test_chunks_pad_with_last_action_and_never_cross_episodes():
    actions = np.arange(8, dtype=np.float32)[:, None] * np.ones((1, 2), np.float32)  # row r == r
    data = EpisodeData(actions, [3, 8])
    ds = ChunkDataset(data, None, horizon=4)
    assert len(ds) == 8
    c = ds.chunks()
    np.testing.assert_array_equal(c[0, :, 0], [0, 1, 2, 2])  # padded with episode 0's last action
    np.testing.assert_array_equal(c[2, :, 0], [2, 2, 2, 2])
    np.testing.assert_array_equal(c[3, :, 0], [3, 4, 5, 6])
    np.testing.assert_array_equal(c[7, :, 0], [7, 7, 7, 7])
    np.testing.assert_array_equal(ds.start_rows, np.arange(8))
    np.testing.assert_array_equal(ds.chunk_episode, [0, 0, 0, 1, 1, 1, 1, 1])
    ds2 = ChunkDataset(data, np.array([1]), horizon=4, stride=2)
    np.testing.assert_array_equal(ds2.start_rows, [3, 5, 7])
    np.testing.assert_array_equal(ds2.chunks()[:, :, 0], [[3, 4, 5, 6], [5, 6, 7, 7], [7, 7, 7, 7]])
    assert c.dtype == np.float32


def test_lazy_and_in_memory_chunks_agree():
    data = make([5, 1, 40, 7, 3000, 2])
    a = data.actions
    lazy = EpisodeData(ConcatRows([a[:30], a[30:31], a[31:]]), data.episode_ends)
    cached = EpisodeData(BlockCache(data.actions, block_rows=16, max_bytes=16 * 3 * 4 * 3), data.episode_ends)
    for stride in (1, 4):
        ref = ChunkDataset(data, None, 10, stride).chunks()
        for d in (lazy, cached):
            np.testing.assert_array_equal(ChunkDataset(d, None, 10, stride).chunks(), ref)
    ds = ChunkDataset(lazy, None, 10)
    idx = np.array([3000, 5, 5, 0, 3049])  # a few chunks far apart inside the 3000-step episode
    np.testing.assert_array_equal(ds.chunks(idx), ChunkDataset(data, None, 10).chunks(idx))


def test_single_source_sampling_is_unchanged():
    data = make([10, 20, 30])
    ds = ChunkDataset(data, np.array([0, 2]), 5)
    expect = ds.chunks(np.random.default_rng(7).integers(0, len(ds), size=32))
    np.testing.assert_array_equal(ds.sample(np.random.default_rng(7), 32), expect)


def test_lazy_array_likes_index_like_numpy():
    a = np.random.default_rng(1).normal(size=(50, 4)).astype(np.float32)
    views = [ConcatRows([a[:7], a[7:8], a[8:]]), BlockCache(a, block_rows=6, max_bytes=100),
             ColumnSelect(a, [0, 1, 2, 3])]
    idx = np.array([[49, 0, 3], [3, 7, 8]])
    for v in views:
        assert v.shape == a.shape and len(v) == 50
        np.testing.assert_array_equal(v[5:23], a[5:23])
        np.testing.assert_array_equal(v[-1], a[-1])
        np.testing.assert_array_equal(v[idx], a[idx])
        np.testing.assert_array_equal(v[3:40:7], a[3:40:7])
        np.testing.assert_array_equal(v[10:2], a[10:2])
        np.testing.assert_array_equal(v[2:9, [1, 3]], a[2:9][:, [1, 3]])
        np.testing.assert_array_equal(np.asarray(v), a)
        with pytest.raises(IndexError):
            v[50]
    np.testing.assert_array_equal(ColumnSelect(ConcatRows([a]), [3, 0])[4:9], a[4:9][:, [3, 0]])


# ---- split -------------------------------------------------------------------------------------------


def test_split_is_seeded_disjoint_and_never_leaks_chunks():
    data = make([7, 12, 3, 25, 9, 14, 5, 30, 11, 6])
    tr, va = split_episodes(data.num_episodes, 0.3, seed=3)
    tr2, va2 = split_episodes(data.num_episodes, 0.3, seed=3)
    np.testing.assert_array_equal(tr, tr2)
    np.testing.assert_array_equal(va, va2)
    assert len(va) == 3 and not set(tr) & set(va) and set(tr) | set(va) == set(range(10))
    assert not np.array_equal(va, split_episodes(data.num_episodes, 0.3, seed=4)[1])
    train, val = ChunkDataset(data, tr, 8), ChunkDataset(data, va, 8)
    rows_train = set(train.row_indices(np.arange(len(train))).ravel().tolist())
    rows_val = set(val.row_indices(np.arange(len(val))).ravel().tolist())
    assert not rows_train & rows_val  # no action row is seen by both sides
    assert set(train.chunk_episode.tolist()) == set(tr.tolist())
    sampled = train.sample_indices(np.random.default_rng(0), 2000)
    assert set(train.locate(sampled)[0].tolist()) <= set(tr.tolist())
    assert split_episodes(1, 0.2, 0)[1].size == 0 and split_episodes(2, 0.01, 0)[1].size == 1
    with pytest.raises(ValueError, match="val_fraction"):
        split_episodes(10, 1.0, 0)


def test_split_within_each_source():
    groups = np.array([0] * 3 + [1] * 40 + [2] * 2)
    tr, va = split_episodes(len(groups), 0.1, seed=0, groups=groups)
    assert not set(tr) & set(va) and len(tr) + len(va) == len(groups)
    for g, n_val in ((0, 1), (1, 4), (2, 1)):  # every source has validation episodes
        assert int((groups[va] == g).sum()) == n_val
    np.testing.assert_array_equal(va, split_episodes(len(groups), 0.1, seed=0, groups=groups)[1])


def test_added_training_episodes_keep_the_held_out_set_and_never_leak_it():
    data, extra = make([7, 12, 3, 25, 9, 14, 5, 30, 11, 6]), make([8, 9, 10], seed=1, source="extra")
    split = split_data(data, 0.3, seed=3)
    merged, new, info = add_training_episodes(data, split, extra)
    assert merged.num_episodes == 13 and info == {"source": "extra", "episodes": 3, "steps": 27}
    np.testing.assert_array_equal(new.val, split.val)  # scored on the same chunks as without them
    np.testing.assert_array_equal(new.train, np.concatenate([split.train, [10, 11, 12]]))
    same = ChunkDataset(data, split.val, 4).chunks()
    np.testing.assert_array_equal(ChunkDataset(merged, new.val, 4).chunks(), same)
    last = ChunkDataset(extra, [2], 4).chunks()
    np.testing.assert_array_equal(ChunkDataset(merged, [12], 4).chunks(), last)
    a = np.asarray(data.actions)
    v = int(split.val[0])
    copy = EpisodeData(a[data.episode_starts[v]:data.episode_ends[v]].copy(), [data.episode_ends[v] -
                       data.episode_starts[v]], source="copy")
    with pytest.raises(ValueError, match=r"copy: episodes \[0\] repeat held-out episodes"):
        add_training_episodes(data, split, copy)
    with pytest.raises(ValueError, match="has 2-D actions"):
        add_training_episodes(data, split, make([5], dim=2, source="narrow"))


def test_added_training_episodes_refuse_a_mixture_and_name_bundled_sets(three_sources):
    tmp, a, _, _ = three_sources
    mix = load_data(f"{tmp}/a.npz:1.0,{tmp}/b:3")
    with pytest.raises(ValueError, match="cannot be merged with the mixture"):
        add_training_episodes(a, split_data(a, 0.2, 0), mix)
    mt10 = load_data("metaworld-mt10")
    extra = EpisodeData(np.asarray(mt10.actions)[:50] + 0.5, [50], source=mt10.source)  # an install path
    merged, _, info = add_training_episodes(mt10, split_data(mt10, 0.1, 0), extra)
    assert info["source"] == "metaworld-mt10" and merged.source.startswith("metaworld-mt10 + metaworld-mt10")


# ---- spec syntax -------------------------------------------------------------------------------------


def test_parse_spec(tmp_path):
    (tmp_path / "a:b.npz").write_bytes(b"")
    assert parse_spec("metaworld-mt10") == [SourceSpec("metaworld-mt10")]
    assert parse_spec(f"{tmp_path}/a:b.npz") == [SourceSpec(f"{tmp_path}/a:b.npz")]  # existing path, literal
    assert parse_spec("x.h5:1.0,y_dir:5") == [SourceSpec("x.h5", 1.0), SourceSpec("y_dir", 5.0)]
    assert parse_spec("x.h5:2@0-2,6,y:1e-1@1") == [SourceSpec("x.h5", 2.0, (0, 1, 2, 6)),
                                                   SourceSpec("y", 0.1, (1,))]
    assert parse_spec("x.h5@3,1") == [SourceSpec("x.h5", None, (3, 1))]
    assert parse_spec("metaworld-mt10:3,metaworld-mt10") == [SourceSpec("metaworld-mt10", 3.0),
                                                             SourceSpec("metaworld-mt10")]


@pytest.mark.parametrize("weight", ["0", "-1", "abc", "nan", "inf", ""])
def test_mixture_weight_must_be_positive(weight):
    with pytest.raises(ValueError, match=rf"mixture weight '{weight}' is not a positive number"):
        load_data(f"metaworld-mt10:{weight},metaworld-mt10:1")


def test_spec_errors():
    with pytest.raises(ValueError, match="empty entry"):
        load_data("metaworld-mt10,,metaworld-mt10")
    with pytest.raises(ValueError, match="is not a list of action dims"):
        load_data("metaworld-mt10@x")
    with pytest.raises(ValueError, match=r"dim\(s\) \[4\] selected but the actions have 4 dims"):
        load_data("metaworld-mt10@0,4")
    with pytest.raises(FileNotFoundError, match="Did you mean the bundled dataset 'metaworld-mt10'"):
        load_data("metaworld-mt1")
    with pytest.raises(FileNotFoundError, match="'nope.h5' is neither a bundled or generated dataset"):
        load_data("metaworld-mt10:1,nope.h5:2")


# ---- mixtures ----------------------------------------------------------------------------------------


@pytest.fixture
def three_sources(tmp_path):
    a, b, c = make([4] * 10, seed=1), make([50, 60, 70, 80], seed=2), make([5, 6, 7], dim=4, seed=3)
    write_npz(tmp_path / "a.npz", a)
    formats.write_memmap(tmp_path / "b", b)
    write_npz(tmp_path / "c.npz", c)
    return tmp_path, a, b, c


def test_mixture_concatenates_and_samples_in_ratio(three_sources):
    tmp, a, b, _ = three_sources
    mix = load_data(f"{tmp}/a.npz:1.0,{tmp}/b:3")
    assert isinstance(mix.actions, ConcatRows)  # b is memory-mapped: concatenated lazily
    assert mix.num_episodes == 14 and mix.num_sources == 2
    np.testing.assert_array_equal(mix.episode_source, [0] * 10 + [1] * 4)
    np.testing.assert_array_equal(mix.source_weights, [1.0, 3.0])
    np.testing.assert_array_equal(np.asarray(mix.actions[:]), np.concatenate([a.actions, b.actions]))
    ds = ChunkDataset(mix, None, 5)
    np.testing.assert_array_equal(ds.chunks(), np.concatenate([ChunkDataset(a, None, 5).chunks(),
                                                               ChunkDataset(b, None, 5).chunks()]))
    # a has 40 chunks and b 260, but the weights ask for 1:3 -> P(a) = 0.25 whatever the sizes
    n = 40_000
    idx = ds.sample_indices(np.random.default_rng(0), n)
    src = ds.chunk_source(idx)
    frac = (src == 0).mean()
    assert abs(frac - 0.25) < 5 * np.sqrt(0.25 * 0.75 / n), frac
    # within a source, chunks are uniform: every chunk of a is drawn ~ n * 0.25 / 40 = 250 times
    counts = np.bincount(idx[src == 0], minlength=40)[:40]
    chi2 = ((counts - counts.mean()) ** 2 / counts.mean()).sum()
    assert chi2 < 39 + 6 * np.sqrt(2 * 39), chi2  # chi-square with 39 dof, generous bound
    sampled = ds.sample(np.random.default_rng(1), 8)
    assert sampled.shape == (8, 5, 3)
    np.testing.assert_allclose(ds.source_probabilities(), [0.25, 0.75])


def test_mixture_split_and_sampling_respect_the_split(three_sources):
    tmp, *_ = three_sources
    mix = load_data(f"{tmp}/a.npz:1,{tmp}/b:1")
    tr, va = split_data(mix, 0.25, seed=0)
    assert set(mix.episode_source[va]) == {0, 1}  # each source has validation episodes
    train = ChunkDataset(mix, tr, 5)
    idx = train.sample_indices(np.random.default_rng(0), 5000)
    assert set(train.locate(idx)[0].tolist()) <= set(tr.tolist())
    # a dataset holding one source only samples from it
    only_b = ChunkDataset(mix, np.flatnonzero(mix.episode_source == 1), 5)
    assert set(only_b.chunk_source(only_b.sample_indices(np.random.default_rng(0), 500)).tolist()) == {1}
    np.testing.assert_allclose(only_b.source_probabilities(), [0.0, 1.0])


def test_mixture_dims_must_match_unless_mapped(three_sources):
    tmp, a, _, c = three_sources
    with pytest.raises(ValueError, match=r"different action dims: .*a\.npz \(3-D\), .*c\.npz \(4-D\); map "
                                         r"them onto the same dims with PATH:WEIGHT@DIMS"):
        load_data(f"{tmp}/a.npz:1,{tmp}/c.npz:2")
    mix = load_data(f"{tmp}/a.npz:1,{tmp}/c.npz:2@0,1,3")
    assert mix.action_dim == 3 and mix.source_names[1].endswith("c.npz@0,1,3")
    np.testing.assert_array_equal(np.asarray(mix.actions[:]),
                                  np.concatenate([a.actions, c.actions[:, [0, 1, 3]]]))
    lazy = load_data(f"{tmp}/b@2,0")
    assert isinstance(lazy.actions, ColumnSelect)
    np.testing.assert_array_equal(ChunkDataset(lazy, None, 5).chunks(),
                                  ChunkDataset(make([50, 60, 70, 80], seed=2), None, 5).chunks()[..., [2, 0]])


def test_mixture_nan_names_the_source_file(three_sources):
    tmp, a, *_ = three_sources
    bad = EpisodeData(a.actions.copy(), a.episode_ends)
    bad.actions[9, 1] = np.nan
    write_npz(tmp / "bad.npz", bad)
    with pytest.raises(ValueError, match=r"bad\.npz: NaN/inf action in episode 2 at step 1 \(row 9, dims"):
        load_data(f"{tmp}/a.npz:1,{tmp}/bad.npz:1")


def test_info_mixture_and_warnings(three_sources, capsys):
    tmp, a, *_ = three_sources
    odd = a.actions.copy()
    odd[:, 2] = 0.5  # constant dim
    odd[3, 0] = 1e6  # huge outlier
    odd[17, 1] = np.inf
    write_npz(tmp / "odd.npz", EpisodeData(odd, a.episode_ends))
    info = summarize(load_data(f"{tmp}/odd.npz:1,{tmp}/b:4", check=False))
    assert [s["probability"] for s in info["sources"]] == [0.2, 0.8]
    assert info["sources"][1]["episodes"] == 4 and info["episodes"] == 14
    w = " | ".join(info["sources"][0]["warnings"])
    assert "dim 2 is constant (0.5)" in w and "dim 0: 1 huge outliers" in w
    assert "1 action rows contain NaN/inf (dims [1]; first at episode 4 step 1 (row 17))" in w
    text = format_info(info)
    assert "source 1:" in text and "WARNING: dim 2 is constant" in text
    assert cli_main(["data", "info", f"{tmp}/odd.npz"]) == 0
    assert "dim 2 is constant" in capsys.readouterr().out


# ---- bad input (format independent) ------------------------------------------------------------------


def test_npz_bad_inputs(tmp_path):
    np.savez(tmp_path / "nokey.npz", acts=np.zeros((4, 2)), episode_ends=[4])
    with pytest.raises(ValueError, match=r"nokey\.npz: missing key\(s\) \['actions'\]; keys present: "
                                         r"\['acts', 'episode_ends'\]"):
        load_data(tmp_path / "nokey.npz")
    assert load_data(tmp_path / "nokey.npz", action_key="acts").num_steps == 4
    np.savez(tmp_path / "ragged.npz", actions=np.zeros((10, 2)), episode_ends=[4, 9])
    with pytest.raises(ValueError, match=r"ragged\.npz: ragged episodes: episode_ends ends at 9 but there a"):
        load_data(tmp_path / "ragged.npz")
    np.savez(tmp_path / "empty.npz", actions=np.zeros((10, 2)), episode_ends=[4, 4, 10])
    with pytest.raises(ValueError, match=r"empty\.npz: episode 1 is empty"):
        load_data(tmp_path / "empty.npz")
    np.savez(tmp_path / "shape.npz", actions=np.zeros(10), episode_ends=[10])
    with pytest.raises(ValueError, match=r"shape\.npz: 'actions' must have shape \(N, D\), got \(10,\)"):
        load_data(tmp_path / "shape.npz")
    np.savez(tmp_path / "obs.npz", actions=np.zeros((10, 2)), observations=np.zeros((9, 3)),
             episode_ends=[10])
    with pytest.raises(ValueError, match=r"obs\.npz: observations have shape \(9, 3\) but actions have 10"):
        load_data(tmp_path / "obs.npz")
    acts = np.zeros((10, 2))
    acts[7, 1] = np.nan
    np.savez(tmp_path / "nan.npz", actions=acts, episode_ends=[4, 10])
    with pytest.raises(ValueError, match=r"nan\.npz: NaN/inf action in episode 1 at step 3"):
        load_data(tmp_path / "nan.npz")
    good = (tmp_path / "nan.npz").read_bytes()
    (tmp_path / "trunc.npz").write_bytes(good[: len(good) - 30])
    with pytest.raises(ValueError, match=r"trunc\.npz: not a readable \.npz file \(truncated"):
        load_data(tmp_path / "trunc.npz")
    (tmp_path / "fake.npz").write_text("actions,episode_ends\n")
    with pytest.raises(ValueError, match=r"fake\.npz: the extension '\.npz' says npz but the file is not"):
        load_data(tmp_path / "fake.npz")
    np.save(tmp_path / "single.npy", np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"single\.npy: a single \.npy array has no episode boundaries"):
        load_data(tmp_path / "single.npy")


def test_cli_reports_bad_input_without_traceback(tmp_path, capsys):
    (tmp_path / "x.h5").write_text("plain text")
    assert cli_main(["data", "info", str(tmp_path / "x.h5")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("catok: error: ") and "x.h5" in err and "Traceback" not in err


def test_display_source_names_bundled_data(mt10):
    from catok.data.spec import display_source

    assert display_source(mt10.source) == "metaworld-mt10"
    assert display_source("runs/x.npz") == "runs/x.npz"


def test_data_package_has_no_import_cycle_and_small_modules():
    """Every import between catok.data's modules (function-level ones too) forms no cycle, and no
    module passes 450 lines (one module per format reader)."""
    import ast
    from pathlib import Path

    import catok.data

    root = Path(catok.data.__file__).parent
    files = {p: ".".join(("catok", "data", *p.relative_to(root).with_suffix("").parts))
             for p in root.rglob("*.py")}
    files = {p: name.removesuffix(".__init__") for p, name in files.items()}
    graph = {}
    for path, name in files.items():
        assert len(path.read_text().splitlines()) <= 450, f"{path} has more than 450 lines"
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                target = f"{base}.{node.module}" if node.module else base
                deps.update({target} | {f"{target}.{a.name}" for a in node.names})
        graph[name] = {d for d in deps if d in files.values() and d != name}
    assert "catok.data.formats.lerobot" in graph and "catok.data.names" in graph["catok.data.episodes"]

    def visit(node, stack):
        assert node not in stack, f"import cycle: {' -> '.join([*stack, node])}"
        for dep in graph[node]:
            visit(dep, [*stack, node])

    for name in graph:
        visit(name, [])
