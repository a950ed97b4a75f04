"""Ground-truth geometry shared by the tasks' success predicates.

Everything here reads the simulated plant (poses, joint positions and the
scene graph's contact queries); like the predicates, it is for the
benchmark only (tests/test_honesty.py).
"""

import numpy as np
from pydrake.math import RigidTransform


def body_pose(plant, plant_context, name: str) -> RigidTransform:
    """X_WB of the body named `name` (the tasks' objects are one-body
    models whose body is named like the model)."""
    return plant.EvalBodyPoseInWorld(plant_context, plant.GetBodyByName(name))


def frame_pose(plant, plant_context, model: str, frame: str) -> RigidTransform:
    """X_WF of a frame the model's SDF declares (a hole, a spout tip)."""
    instance = plant.GetModelInstanceByName(model)
    return plant.GetFrameByName(frame, instance).CalcPoseInWorld(
        plant_context)


def joint_position(plant, plant_context, joint: str) -> float:
    """The position of a one-dof joint (a drawer's slide), m or rad."""
    return float(plant.GetJointByName(joint).GetOnePosition(plant_context))


def tilt_degrees(X_WB: RigidTransform) -> float:
    """The angle between the body's +z axis and the world's +z axis."""
    z = X_WB.rotation().matrix()[2, 2]
    return float(np.degrees(np.arccos(np.clip(z, -1.0, 1.0))))


def cube_tilt_degrees(X_WB: RigidTransform) -> float:
    """The tilt of a cube whichever face is down: the angle between the
    world's +z axis and the nearest of the body's six face normals."""
    nearest = np.max(np.abs(X_WB.rotation().matrix()[2, :]))
    return float(np.degrees(np.arccos(np.clip(nearest, -1.0, 1.0))))


def _model_geometries(plant, name: str) -> set:
    instance = plant.GetModelInstanceByName(name)
    geometries = set()
    for body_index in plant.GetBodyIndices(instance):
        geometries.update(plant.GetCollisionGeometriesForBody(
            plant.get_body(body_index)))
    return geometries


def models_in_contact(plant, plant_context, model_a: str,
                      model_b: str) -> bool:
    """Whether any collision geometry of model_a penetrates one of model_b
    (resting contact under point contact penetrates by micrometres)."""
    query = plant.get_geometry_query_input_port().Eval(plant_context)
    a = _model_geometries(plant, model_a)
    b = _model_geometries(plant, model_b)
    for pair in query.ComputePointPairPenetration():
        if ((pair.id_A in a and pair.id_B in b)
                or (pair.id_A in b and pair.id_B in a)):
            return True
    return False


def held_by_gripper(plant, plant_context, model: str,
                    gripper: str = "robotiq_2f85") -> bool:
    """Whether the gripper touches the object (then it is not released)."""
    if not plant.HasModelInstanceNamed(gripper):
        return False
    return models_in_contact(plant, plant_context, model, gripper)


def segment_crosses_box(p0, p1, lower, upper) -> bool:
    """Whether the segment p0-p1 meets the axis-aligned box [lower, upper]
    (slab test)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    d = p1 - p0
    t0, t1 = 0.0, 1.0
    for axis in range(3):
        if abs(d[axis]) < 1e-12:
            if not lower[axis] <= p0[axis] <= upper[axis]:
                return False
            continue
        a = (lower[axis] - p0[axis]) / d[axis]
        b = (upper[axis] - p0[axis]) / d[axis]
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
        if t0 > t1:
            return False
    return True
