"""The pure geometry of the grounding stage (no Drake systems here).

Modules, in the order the stage uses them:
- depth: pinhole lifting/projection, bilinear depth sampling, and the
  calibration of generated depth to metres (RANSAC affine; median baseline).
- rigid: Kabsch, 3-point RANSAC, object motion from object flow, ICP.
- switching: the rule choosing object flow or hand flow.
- hand: contact onset, contact fingertip, dual-anchor scale, palm frame,
  out-of-view rejection, the non-prehensile surface term, hand-flow poses.
- transforms: NovaPlan's relative_ee_transforms.npy convention and files.
- end_effector: X_WE(t) = X_WO(t) X_OE, camera-frame motion to world poses.

Bad input raises GroundingError (a ValueError) naming the field; a video that
cannot be grounded is a result with a reason, never an exception.
"""

from novaplan_drake.grounding.errors import GroundingError

__all__ = ["GroundingError"]
