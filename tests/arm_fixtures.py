"""Shared fixtures: the FR3 control model without a station."""

from pydrake.math import RigidTransform
from pydrake.multibody.tree import SpatialInertia, UnitInertia

from novaplan_drake.controllers import make_arm_control_model

FR3_URL = "package://novaplan_models/fr3/fr3.urdf"


def make_model(payload_mass=0.9):
    payload = SpatialInertia(
        payload_mass, [0, 0, 0.06],
        UnitInertia.SolidBox(0.08, 0.08, 0.12).ShiftFromCenterOfMass(
            [0, 0, -0.06]))
    return make_arm_control_model(
        arm_model_file=FR3_URL, X_W0=RigidTransform(),
        payload_inertia_about_flange=payload,
        X_FlangeTcp=RigidTransform([0, 0, 0.154]))
