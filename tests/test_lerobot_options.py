"""The options of LeRobot's tokenizer script on ``catok train`` (catok.action_transform): encoded dims,
actions relative to the state, the normalization mode; saved beside the normalizer, undone on decode.
No LeRobot needed: the data are a catok .npz with a state."""

from __future__ import annotations

import json

import numpy as np
import pytest

from catok import CATokTokenizer
from catok.action_transform import TRANSFORM_NAME, ActionTransform, parse_ranges
from catok.cli import main
from catok.data import EpisodeData, load_data, write_npz
from catok.data.episodes import ChunkDataset


def test_dim_ranges_are_lerobots_half_open_ranges():
    assert parse_ranges("0:6,7:23", 24) == (*range(6), *range(7, 23))
    assert parse_ranges("3, 0:2", 4) == (3, 0, 1)
    with pytest.raises(ValueError, match=r"'6:2' is not a dim or a range start:end with end > start"):
        parse_ranges("0:3,6:2", 8)
    with pytest.raises(ValueError, match=r"\[7\] outside the actions' 7 dims \(0..6\)"):
        parse_ranges("0:8", 7)
    with pytest.raises(ValueError, match="name a dim twice"):
        parse_ranges("0:3,2", 7)


def test_options_are_checked():
    assert ActionTransform.from_options(7) is None  # nothing asked: no transform file at all
    with pytest.raises(ValueError, match="'MEAN_STD' is not supported .unbounded"):
        ActionTransform.from_options(7, normalization_mode="MEAN_STD")
    with pytest.raises(ValueError, match="relative dims need the state: give its key"):
        ActionTransform.from_options(7, relative_dims="0:3")
    with pytest.raises(ValueError, match=r"relative dims \[5\] are not among the encoded dims \[0, 1, 2\]"):
        ActionTransform.from_options(7, "0:3", "0,5", "state")
    t = ActionTransform.from_options(7, "0:3,6:7", "1", "observation.state", "quantile10")
    assert (t.action_dim, t.relative_positions, t.normalization_mode) == (4, [1], "QUANTILE10")
    assert ActionTransform.from_dict(json.loads(json.dumps(t.to_dict()))) == t


@pytest.fixture
def data_with_state():
    rng = np.random.default_rng(0)
    lengths = [30, 25, 40, 35, 28, 33, 31, 27, 38, 29]
    n = sum(lengths)
    actions = np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0).astype(np.float32) + [0.0, 5.0, 0.0]
    state = (actions + rng.normal(0, 0.01, (n, 3))).astype(np.float32) @ np.eye(3, 5, dtype=np.float32)
    return EpisodeData(actions=actions, episode_ends=np.cumsum(lengths), observations=state, source="walk")


def test_chunks_are_relative_to_the_state_at_their_first_step(data_with_state):
    t = ActionTransform.from_options(3, "0,1", "1", "s")
    data = t.apply(data_with_state)
    assert data.action_dim == 2
    ds = ChunkDataset(data, None, 8)
    idx = np.array([0, 5, 40, 300])
    rows = ds.row_indices(idx)
    want = data_with_state.actions[rows][..., :2].copy()
    want[..., 1] -= data_with_state.observations[rows[:, 0], 1][:, None]
    np.testing.assert_allclose(ds.chunks(idx), want, atol=1e-6)
    no_state = EpisodeData(actions=data_with_state.actions, episode_ends=data_with_state.episode_ends)
    with pytest.raises(ValueError, match=r"relative dims \[1\]: <memory> has no state \(load it"):
        t.apply(no_state)


@pytest.mark.parametrize("mode", ["min_max", "identity"])
def test_catok_train_with_lerobot_options_and_decode_with_the_state(tmp_path, data_with_state, mode):
    write_npz(tmp_path / "walk.npz", data_with_state)
    out = tmp_path / "tok"
    assert main(["train", "--data", str(tmp_path / "walk.npz"), "--preset", "tiny", "--steps", "2",
                 "--out", str(out), "--no-progress", "--state-key", "observations", "--encoded-dims", "0:2",
                 "--relative-dims", "1", "--normalization-mode", mode]) == 0
    saved = json.loads((out / TRANSFORM_NAME).read_text())
    assert saved["encoded_dims"] == [0, 1] and saved["relative_dims"] == [1]
    assert saved["normalization_mode"] == mode.upper() and saved["state_key"] == "observations"
    tok = CATokTokenizer.from_pretrained(out)
    assert tok.action_dim == 2 and tok.action_transform.source_dim == 3
    data = load_data(tmp_path / "walk.npz", state_key="observations")
    train_eps = np.asarray(json.loads((out / "split.json").read_text())["train"])
    rel = ChunkDataset(tok.action_transform.apply(data), train_eps, 20).chunks().reshape(-1, 2)
    if mode == "min_max":  # fitted on the relative chunks: dim 1 is centred near 0, not near 5
        np.testing.assert_allclose(tok.normalizer.q_low, rel.min(0), rtol=1e-5)
        np.testing.assert_allclose(tok.normalizer.q_high, rel.max(0), rtol=1e-5)
    else:
        assert tok.normalizer.q_low.tolist() == [-1, -1] and tok.normalizer.q_high.tolist() == [1, 1]
    chunk = data.actions[100:120][None]  # absolute, all 3 dataset dims
    state = data.observations[100][None]
    ids = tok.encode(chunk, state=state)
    relative = chunk[..., :2] - np.array([0.0, state[0, 1]], np.float32)
    np.testing.assert_array_equal(ids, tok.encode(relative))
    np.testing.assert_allclose(tok.decode(ids, state=state)[..., 1] - tok.decode(ids)[..., 1], state[0, 1],
                               rtol=1e-6)
    with pytest.raises(ValueError, match=r"state must be \(B, S\) or \(S,\) with S > 1"):
        tok.decode(ids, state=np.zeros((1, 1)))
