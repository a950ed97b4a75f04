"""Known-answer tests for novaplan_drake.grounding.switching."""

import numpy as np
from scipy.spatial.transform import Rotation

from novaplan_drake.grounding.rigid import ObjectMotionEstimate
from novaplan_drake.grounding.switching import (
    choose_motion_source, choose_motion_source_for_estimate)
from novaplan_drake.types import MotionSourceKind


def _angles(*degrees):
    return np.deg2rad(np.asarray(degrees, dtype=float))


def test_44_degrees_keeps_object_flow():
    """A 44 degree adjacent rotation is under theta_max: object flow."""
    decision = choose_motion_source(True, _angles(3.0, 44.0, 2.0))
    assert decision.choice == MotionSourceKind.OBJECT
    assert decision.choice == "object"
    assert not decision.switch_to_hand
    assert "44.0 deg" in decision.reason and "45.0" in decision.reason
    assert decision.worst_step == 2


def test_46_degrees_switches_to_hand_flow():
    """A 46 degree adjacent rotation exceeds theta_max: hand flow."""
    decision = choose_motion_source(True, _angles(3.0, 2.0, 46.0))
    assert decision.choice == "hand" and decision.switch_to_hand
    assert "46.0 deg at frames 2->3 exceeds theta_max 45.0" in decision.reason
    assert abs(decision.max_adjacent_rotation_deg - 46.0) < 1e-9


def test_exactly_theta_max_does_not_switch():
    """Only a rotation strictly greater than theta_max switches."""
    assert choose_motion_source(True, _angles(45.0)).choice == "object"
    assert choose_motion_source(True, _angles(20.0),
                                theta_max_deg=15.0).choice == "hand"


def test_invalid_object_flow_uses_hand_flow():
    """Invalid object flow chooses hand flow and says so."""
    decision = choose_motion_source(False, _angles(1.0, 1.0),
                                    object_flow_reason="frame 4 lost")
    assert decision.choice == "hand"
    assert "object flow invalid (frame 4 lost)" in decision.reason
    nan_decision = choose_motion_source(True, [0.01, np.nan])
    assert nan_decision.choice == "hand"
    assert "non-finite" in nan_decision.reason


def test_selection_table_when_hand_flow_validity_is_known():
    """Switch without valid hand flow keeps valid object flow, else none."""
    kept = choose_motion_source(True, _angles(60.0), hand_flow_valid=False)
    assert kept.choice == "object" and kept.switch_to_hand
    none = choose_motion_source(False, _angles(1.0), hand_flow_valid=False)
    assert none.choice == MotionSourceKind.NONE
    hand = choose_motion_source(True, _angles(60.0), hand_flow_valid=True)
    assert hand.choice == "hand"
    assert hand.to_dict()["selected_flow"] == "hand"


def test_switching_from_an_object_motion_estimate():
    """The estimate's failed frames and rotations feed the rule."""
    num_frames = 4
    motions = np.tile(np.eye(4), (num_frames, 1, 1))
    for frame, degrees in enumerate([0.0, 10.0, 20.0, 66.0]):
        motions[frame, :3, :3] = Rotation.from_rotvec(
            [0.0, np.deg2rad(degrees), 0.0]).as_matrix()
    estimate = ObjectMotionEstimate(
        motions=motions, valid=np.ones(num_frames, dtype=bool),
        inlier_ratios=np.ones(num_frames), residuals_rms=np.zeros(num_frames),
        num_usable_points=np.full(num_frames, 50), methods=("identity",)
        + ("direct",) * 3, reasons=("",) * num_frames)
    decision = choose_motion_source_for_estimate(estimate)
    assert decision.choice == "hand"
    assert "46.0 deg at frames 2->3" in decision.reason
    invalid = ObjectMotionEstimate(
        motions=np.tile(np.eye(4), (num_frames, 1, 1)),
        valid=np.array([True, True, False, True]),
        inlier_ratios=np.ones(num_frames), residuals_rms=np.zeros(num_frames),
        num_usable_points=np.full(num_frames, 50),
        methods=("identity", "direct", "failed", "direct"),
        reasons=("",) * num_frames)
    decision = choose_motion_source_for_estimate(invalid)
    assert decision.choice == "hand"
    assert "rigid fit failed at frames [2]" in decision.reason
