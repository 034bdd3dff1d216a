"""Where the errors sit: grouping chunks by what they contain, and each group's share of the misses."""

import numpy as np
import pytest

from catok import metrics
from catok.breakdown import GROUPS, breakdown_markdown, chunk_groups, error_breakdown


def _chunks() -> np.ndarray:
    """12 chunks (H=10, D=2): 3 with a step, 3 saturated, 6 smooth ramps of growing slope."""
    t = np.linspace(0, 1, 10)[:, None]
    out = []
    for _ in range(3):
        c = np.zeros((10, 2))
        c[5:, 1] = 0.8  # a gripper-like jump of 0.8 in one step
        out.append(c)
    for _ in range(3):
        out.append(np.full((10, 2), 1.0))  # held at the clip bound
    for slope in (0.01, 0.02, 0.1, 0.2, 0.4, 0.6):
        out.append(np.repeat(slope * t, 2, axis=1) - 0.5)
    return np.stack(out)


def test_chunk_groups_by_hand():
    g = chunk_groups(_chunks())
    assert g.tolist() == ["step"] * 3 + ["saturated"] * 3 + ["slow"] * 2 + ["middle"] * 2 + ["fast"] * 2
    assert set(g) <= set(GROUPS)
    # a higher threshold no longer sees the 0.8 jump as a step
    assert chunk_groups(_chunks(), step_threshold=1.0)[0] != "step"


def test_breakdown_puts_the_misses_where_the_errors_are():
    gt = _chunks()
    pred = gt.copy()
    pred[:3, :, 0] += 0.5  # only the step chunks are wrong, only in dim 0
    res = error_breakdown(pred, gt, sigma=0.02)
    assert res["vrr"] == pytest.approx(9 / 12)
    assert res["vrr"] == pytest.approx(metrics.vrr(pred, gt, (0.02,))["0.02"])  # the same count as VRR
    assert res["groups"]["step"] == pytest.approx(
        {"chunks": 3, "share": 0.25, "vrr": 0.0, "median_error": np.sqrt(10 * 0.25) / 10,
         "p90_error": np.sqrt(10 * 0.25) / 10, "share_of_misses": 1.0}
    )
    for g in ("saturated", "slow", "middle", "fast"):
        assert res["groups"][g]["vrr"] == 1.0 and res["groups"][g]["share_of_misses"] == 0.0
    assert res["dim_share_of_squared_error"] == pytest.approx([1.0, 0.0])
    lines = breakdown_markdown({"tok": res, "perfect": error_breakdown(gt, gt)})
    md = "\n".join(lines)
    assert "| tok | 0.750 | 0.000 | 1.000 |" in md and "| tok | 3 chunks | 1.00 | 0.00 |" in md
    assert "| perfect | 0 chunks | 0.00 |" in md


def test_breakdown_rejects_bad_input():
    gt = _chunks()
    with pytest.raises(ValueError, match=r"pred has shape \(12, 10, 1\) but gt has \(12, 10, 2\)"):
        error_breakdown(gt[..., :1], gt)
    with pytest.raises(ValueError, match="H >= 2"):
        chunk_groups(gt[:, :1])
    with pytest.raises(ValueError, match="step_threshold must be positive"):
        chunk_groups(gt, step_threshold=0)
    nan_gt = gt.copy()
    nan_gt[2, 4, 1] = np.nan
    with pytest.raises(ValueError, match=r"non-finite value \(nan\) at chunk, step, dim \[2, 4, 1\]"):
        chunk_groups(nan_gt)


def test_a_nan_prediction_is_a_miss_as_vrr_counts_it():
    gt = _chunks()
    pred = gt.copy()
    pred[7, 0, 0] = np.nan
    res = error_breakdown(pred, gt)
    assert res["vrr"] == pytest.approx(11 / 12) == metrics.vrr(pred, gt, (0.02,))["0.02"]
    assert res["groups"]["slow"]["vrr"] == 0.5 and res["groups"]["slow"]["share_of_misses"] == 1.0
