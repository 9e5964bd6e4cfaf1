"""Metrics against a hand computation."""

import numpy as np

from nacr_core import geometry as geo
from nacr_core import metrics


def test_summary_matches_hand_computation():
    R_gt = [np.eye(3)] * 4
    c_gt = [np.zeros(3)] * 4
    R_est = [geo.rotation_from_axis_angle([0, 0, np.deg2rad(a)]) for a in (1.0, 3.0, 6.0)]
    R_est.append(None)  # a failed query
    c_est = [np.array([0.01, 0, 0]), np.array([0, 0.04, 0]), np.array([0, 0, 0.2]), None]
    e = metrics.pose_errors(["a", "b", "c", "d"], R_est, c_est, R_gt, c_gt)
    assert np.allclose(e.rot_deg[:3], [1, 3, 6]) and np.isnan(e.rot_deg[3])
    s = metrics.summarise(e, scale=2.0, metric=True, seconds_per_query=0.5)
    # sorted rot: 1, 3, 6, inf -> median 4.5; trans: 0.01, 0.04, 0.2, inf -> 0.12
    assert np.isclose(s["median_rot_deg"], 4.5)
    assert np.isclose(s["median_trans"], 0.12)
    assert np.isclose(s["median_trans_rel"], 0.06)
    # along the true viewing axis (z): 0, 0, 0.2, inf -> 0.1, / 2
    assert np.isclose(s["median_trans_along_rel"], 0.05)
    assert s["recall_5cm_5deg"] == 0.5  # a and b
    assert s["recall_10cm_5deg"] == 0.5
    assert s["recall_50cm_5deg"] == 0.5  # c fails the 5 deg bound
    assert s["recall_2pct_2deg"] == 0.25  # a: 0.5% and 1 deg
    assert s["recall_5pct_5deg"] == 0.5
    assert s["queries"] == 4 and s["seconds_per_query"] == 0.5
    assert "recall_5cm_5deg" not in metrics.summarise(e, 2.0, False, 0.5)


def test_translation_along_the_viewing_axis_follows_the_true_camera():
    # the true camera turned 90 deg about x looks along world -y
    R_gt = geo.rotation_from_axis_angle([np.pi / 2, 0, 0])
    assert np.allclose(R_gt[:, 2], [0, -1, 0])
    c_gt = np.array([1.0, 2.0, 3.0])
    c_est = [c_gt + [0.3, 0.0, 0.4], c_gt + [0.0, 0.5, 0.0], c_gt + [0.0, -0.2, 0.1]]
    e = metrics.pose_errors(["a", "b", "c"], [R_gt] * 3, c_est, [R_gt] * 3, [c_gt] * 3)
    assert np.allclose(e.trans, [0.5, 0.5, np.hypot(0.2, 0.1)])
    assert np.allclose(e.trans_along, [0.0, 0.5, 0.2])
