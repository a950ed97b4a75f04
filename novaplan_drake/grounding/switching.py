"""The switching rule between object flow and hand flow.

The method's rule (DESIGN.md section 6, interop 7.1): use hand flow when the
object flow is invalid or when any adjacent-frame rotation of the recovered
object motion exceeds theta_max (45 degrees; strictly greater switches). The
choice is made once per step, before execution. When the hand flow's own
validity is known, NovaPlan's selection table applies: switching with no
valid hand flow keeps a valid object flow, and with neither there is none.
"""

import dataclasses as dc

import numpy as np

from novaplan_drake.grounding._validation import as_float_array
from novaplan_drake.grounding.rigid import (
    ObjectMotionEstimate, adjacent_rotation_angles)
from novaplan_drake.types import MotionSourceKind

DEFAULT_THETA_MAX_DEG = 45.0


@dc.dataclass(frozen=True)
class FlowSwitchDecision:
    """Which flow grounds this step, and the figure that decided it.

    `choice` is MotionSourceKind.OBJECT or HAND (a str enum, so it equals
    "object" or "hand"), or NONE when the hand flow is known to be invalid
    too. `worst_step` k names the adjacent pair of frames (k - 1, k) with
    the largest rotation (None when there are fewer than two frames).
    """

    choice: MotionSourceKind
    reason: str
    switch_to_hand: bool
    object_flow_valid: bool
    max_adjacent_rotation_deg: float
    theta_max_deg: float
    worst_step: int | None

    def to_dict(self) -> dict:
        return {
            "selected_flow": self.choice.value,
            "switch_to_hand": self.switch_to_hand,
            "object_flow_valid": self.object_flow_valid,
            "max_adjacent_rotation_deg": self.max_adjacent_rotation_deg,
            "theta_max_deg": self.theta_max_deg,
            "worst_step": self.worst_step,
            "reason": self.reason,
        }


def choose_motion_source(
        object_flow_valid: bool, adjacent_rotation_angles_rad, *,
        theta_max_deg: float = DEFAULT_THETA_MAX_DEG,
        hand_flow_valid: bool | None = None,
        object_flow_reason: str = "") -> FlowSwitchDecision:
    """Applies the switching rule to the object flow's figures.

    adjacent_rotation_angles_rad: the T-1 angles between adjacent frames
    (rigid.adjacent_rotation_angles). A non-finite angle makes the object
    flow invalid (NovaPlan: "no finite rotation"); an empty list (a single
    frame) has no rotation to judge. `hand_flow_valid` None means "not yet
    known" and lets the rule pick hand flow on its own terms.
    """
    angles = as_float_array(adjacent_rotation_angles_rad,
                            "adjacent_rotation_angles_rad").reshape(-1)
    finite = np.isfinite(angles)
    valid = bool(object_flow_valid) and bool(np.all(finite))
    if angles.size and np.any(finite):
        worst = int(np.nanargmax(np.where(finite, angles, -np.inf)))
        max_deg = float(np.rad2deg(angles[worst]))
        worst_step = worst + 1
    else:
        max_deg, worst_step = 0.0, None
    where = (f" at frames {worst_step - 1}->{worst_step}"
             if worst_step is not None else "")
    rotation_figure = (f"max adjacent rotation {max_deg:.1f} deg{where}")

    if not valid:
        why = object_flow_reason or (
            "non-finite adjacent rotation" if not np.all(finite)
            else "object flow marked invalid")
        cause = f"object flow invalid ({why})"
        switch = True
    elif max_deg > theta_max_deg:
        cause = (f"{rotation_figure} exceeds theta_max "
                 f"{theta_max_deg:.1f} deg")
        switch = True
    else:
        cause = (f"object flow valid and {rotation_figure} <= theta_max "
                 f"{theta_max_deg:.1f} deg")
        switch = False

    if not switch:
        choice = MotionSourceKind.OBJECT
        reason = f"{cause}: object flow"
    elif hand_flow_valid is None or hand_flow_valid:
        choice = MotionSourceKind.HAND
        reason = f"{cause}: hand flow"
    elif valid:
        choice = MotionSourceKind.OBJECT
        reason = f"{cause}, but hand flow invalid: object flow kept"
    else:
        choice = MotionSourceKind.NONE
        reason = f"{cause} and hand flow invalid: no flow"
    return FlowSwitchDecision(
        choice=choice, reason=reason, switch_to_hand=switch,
        object_flow_valid=valid, max_adjacent_rotation_deg=max_deg,
        theta_max_deg=float(theta_max_deg), worst_step=worst_step)


def choose_motion_source_for_estimate(
        estimate: ObjectMotionEstimate, *,
        theta_max_deg: float = DEFAULT_THETA_MAX_DEG,
        hand_flow_valid: bool | None = None) -> FlowSwitchDecision:
    """The switching rule for an object_poses_from_flow result.

    Frames that failed to fit make the object flow invalid; the reason
    names them.
    """
    failed = estimate.failed_frames
    object_reason = (f"rigid fit failed at frames {failed}" if failed
                     else "")
    return choose_motion_source(
        estimate.all_valid, adjacent_rotation_angles(estimate.motions),
        theta_max_deg=theta_max_deg, hand_flow_valid=hand_flow_valid,
        object_flow_reason=object_reason)
