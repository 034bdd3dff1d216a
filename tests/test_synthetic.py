"""The generated data kinds: shapes, determinism, their documented properties, and the data-spec names."""

import numpy as np
import pytest

from catok.data import load_data
from catok.data.synthetic import DEFAULT_EPISODES, KINDS, generate


@pytest.mark.parametrize("kind,dim", [("joint", 8), ("bimanual", 14), ("teleop", 7), ("small", 7)])
def test_kinds_shapes_and_determinism(kind, dim):
    a = generate(kind, num_episodes=5)
    b = generate(kind, num_episodes=5)
    assert a.action_dim == dim and a.num_episodes == 5
    np.testing.assert_array_equal(np.asarray(a.actions), np.asarray(b.actions))
    assert np.isfinite(np.asarray(a.actions)).all()
    c = generate(kind, num_episodes=5, seed=1)
    assert not np.array_equal(np.asarray(a.actions)[:50], np.asarray(c.actions)[:50])


def test_joint_targets_respect_limits_and_binary_gripper():
    d = generate("joint", num_episodes=10)
    acts = np.asarray(d.actions)
    assert set(np.unique(acts[:, 7])) <= {-1.0, 1.0}
    assert (acts[:, :7] >= -3.0 - 1e-6).all() and (acts[:, :7] <= 3.7 + 1e-6).all()
    # minimum-jerk segments with holds: some steps hold exactly still, most move a little
    steps = np.concatenate([np.abs(np.diff(d.episode(i)[:, :7], axis=0)).max(axis=1)
                            for i in range(d.num_episodes)])
    assert (steps == 0).mean() > 0.05 and steps.max() < 1.0  # no jumps inside an episode


def test_teleop_is_clipped_and_jittery():
    acts = np.asarray(generate("teleop", num_episodes=10).actions)
    assert np.abs(acts).max() <= 1.0
    # the tremor makes consecutive deltas differ almost everywhere, unlike scripted data
    assert (np.abs(np.diff(acts[:, :6], axis=0)) > 1e-4).mean() > 0.9


def test_data_spec_names_and_episode_counts():
    assert load_data("synthetic-small").num_episodes == DEFAULT_EPISODES["small"]
    big = load_data("synthetic-joint-30")
    assert big.num_episodes == 30
    # the first episodes of a larger draw are the default draw's: a larger set is a superset
    small = generate("joint", num_episodes=10)
    n = int(small.episode_ends[-1])
    np.testing.assert_array_equal(np.asarray(big.actions)[:n], np.asarray(small.actions))
    with pytest.raises(FileNotFoundError, match="synthetic-joint"):
        load_data("synthetic-jiont")
    assert set(KINDS) == set(DEFAULT_EPISODES)


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown synthetic data kind 'arm'"):
        generate("arm")
    with pytest.raises(ValueError, match="num_episodes must be >= 1"):
        generate("joint", num_episodes=0)
