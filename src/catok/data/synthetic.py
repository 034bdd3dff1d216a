"""Generated action data of kinds unlike Meta-World, to check that a recipe generalizes.

Nothing can be downloaded, so each kind is generated from a seeded, documented process:

- ``joint``: absolute joint-position targets of a 7-DoF arm plus a gripper (8-D): minimum-jerk
  segments between random waypoints inside joint limits, with holds, and a binary gripper that
  switches while the arm holds still (motion-planner demonstrations).
- ``bimanual``: two such arms (14-D: 6 joints + gripper each) with partly shared waypoints, so the
  arms are coordinated, and occasional one-arm-only phases.
- ``teleop``: human-like end-effector deltas (7-D: xyz, rpy, gripper): smooth intent velocities
  with correlated (AR(1)) jitter, pauses, overshoot-and-correct moves and a gripper held by hand.
- ``small``: ``teleop``-like data with only 8 episodes (the few-demonstrations case).

Every kind returns an ``EpisodeData`` with per-episode lengths drawn around ``mean_length``.
"""

from __future__ import annotations

import numpy as np

from .episodes import EpisodeData

KINDS: dict[str, str] = {
    "joint": "7-DoF arm + gripper, absolute joint-position targets (minimum-jerk, holds), 8-D",
    "bimanual": "two arms, 14-D absolute joint targets with coordinated waypoints",
    "teleop": "human-like end-effector deltas with correlated jitter, pauses and corrections, 7-D",
    "small": "teleop-like, only 8 episodes",
}
DEFAULT_EPISODES = {"joint": 100, "bimanual": 40, "teleop": 60, "small": 8}

# Joint limits (rad) of a 7-DoF arm in the style of the Franka Panda.
_JOINT_LOW = np.array([-2.8, -1.7, -2.8, -3.0, -2.8, 0.0, -2.8])
_JOINT_HIGH = np.array([2.8, 1.7, 2.8, -0.1, 2.8, 3.7, 2.8])


def _min_jerk(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """(n, d) minimum-jerk path from a to b: s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5."""
    tau = np.linspace(0.0, 1.0, n)[:, None]
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    return a + (b - a) * s


def _arm_episode(rng: np.random.Generator, length: int, home: np.ndarray | None = None,
                 waypoints: list[np.ndarray] | None = None) -> np.ndarray:
    """(length, 8): 7 joint targets + gripper in {-1, 1}."""
    span = _JOINT_HIGH - _JOINT_LOW
    q = home if home is not None else _JOINT_LOW + span * rng.uniform(0.3, 0.7, 7)
    out, grip, g = [], [], -1.0
    k = 0
    while sum(len(o) for o in out) < length:
        if waypoints is not None and k < len(waypoints):
            target = waypoints[k]
        else:
            target = np.clip(q + rng.normal(0, 0.25, 7) * span, _JOINT_LOW, _JOINT_HIGH)
        k += 1
        n = int(rng.integers(12, 40))
        out.append(_min_jerk(q, target, n))
        grip.append(np.full(n, g))
        q = target
        hold = int(rng.integers(0, 12))  # hold still, maybe switch the gripper meanwhile
        if hold:
            out.append(np.repeat(q[None], hold, axis=0))
            if rng.random() < 0.5:
                g = -g
            grip.append(np.full(hold, g))
    arm = np.concatenate(out)[:length]
    return np.concatenate([arm, np.concatenate(grip)[:length, None]], axis=1)


def _joint(rng: np.random.Generator, length: int) -> np.ndarray:
    return _arm_episode(rng, length)


def _bimanual(rng: np.random.Generator, length: int) -> np.ndarray:
    span = _JOINT_HIGH - _JOINT_LOW
    shared = [np.clip(_JOINT_LOW + span * rng.uniform(0.25, 0.75, 7), _JOINT_LOW, _JOINT_HIGH)
              for _ in range(12)]
    mirror = np.array([-1, 1, -1, 1, -1, 1, -1], float)
    left = _arm_episode(rng, length, waypoints=shared)
    right_wp = [np.clip(w * mirror + rng.normal(0, 0.05, 7), _JOINT_LOW, _JOINT_HIGH) for w in shared]
    right = _arm_episode(rng, length, waypoints=right_wp)
    # one-arm phases: the right arm freezes for a while
    if rng.random() < 0.5:
        a = int(rng.integers(0, max(length - 30, 1)))
        right[a:a + 30, :7] = right[a, :7]
    keep = [0, 1, 2, 3, 4, 5, 7]  # 6 joints + gripper per arm
    return np.concatenate([left[:, keep], right[:, keep]], axis=1)


def _teleop(rng: np.random.Generator, length: int) -> np.ndarray:
    """(length, 7) end-effector deltas in [-1, 1] (clipped like a space-mouse)."""
    out = np.zeros((length, 7))
    v = np.zeros(6)
    noise = np.zeros(6)
    g, t = -1.0, 0
    while t < length:
        mode = rng.choice(["move", "pause", "correct"], p=[0.6, 0.2, 0.2])
        n = int(rng.integers(8, 30))
        if mode == "move":
            target = rng.normal(0, 0.5, 6) * (rng.random(6) < 0.6)
        elif mode == "pause":
            target = np.zeros(6)
            if rng.random() < 0.4:
                g = -g
        else:  # overshoot: go past, then come back
            target = -0.6 * v + rng.normal(0, 0.1, 6)
        for _ in range(n):
            if t >= length:
                break
            v = v + 0.2 * (target - v)  # the hand follows its intent with lag
            noise = 0.8 * noise + rng.normal(0, 0.04, 6)  # correlated tremor
            out[t, :6] = v + noise
            out[t, 6] = g
            t += 1
    return np.clip(out, -1.0, 1.0)


_GENERATORS = {"joint": _joint, "bimanual": _bimanual, "teleop": _teleop, "small": _teleop}


def generate(
    kind: str, num_episodes: int | None = None, seed: int = 0, mean_length: int = 120
) -> EpisodeData:
    """``num_episodes`` (default per kind) seeded episodes of ``kind`` as ``EpisodeData`` (float32)."""
    if kind not in _GENERATORS:
        raise ValueError(f"unknown synthetic data kind {kind!r}; expected one of {sorted(_GENERATORS)}")
    n = DEFAULT_EPISODES[kind] if num_episodes is None else int(num_episodes)
    if n < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes!r}")
    rng = np.random.default_rng([seed, sorted(_GENERATORS).index(kind)])
    episodes = []
    for _ in range(n):
        length = int(np.clip(rng.normal(mean_length, mean_length / 4), mean_length / 2, 2 * mean_length))
        episodes.append(_GENERATORS[kind](rng, length).astype(np.float32))
    ends = np.cumsum([len(e) for e in episodes]).astype(np.int64)
    return EpisodeData(np.concatenate(episodes), ends, source=f"synthetic-{kind}")
