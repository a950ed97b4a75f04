"""The arm's joint impedance controller and the model it computes with.

The controller never sees the simulator: it works on a separate "control
plant" that holds the arm alone plus the end effector as one rigid payload
on the flange, the way libfranka is told the end-effector load. That plant is
built from the scenario's arm model file and the payload's inertia, so the
same controller runs against the simulated or the real FR3.
"""

import dataclasses as dc

import numpy as np
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    ModelInstanceIndex,
    SpatialInertia,
)
from pydrake.systems.framework import LeafSystem

from novaplan_drake.resources import configure_parser
from novaplan_drake.scenario import JointImpedanceDriver


@dc.dataclass(frozen=True)
class ArmControlModel:
    """The control plant and the names the stage systems need from it."""

    plant: MultibodyPlant  # finalized, continuous time
    arm: ModelInstanceIndex
    tcp_frame_name: str  # a frame of `plant` (the tool centre point)
    flange_body_name: str

    @property
    def num_joints(self) -> int:
        return self.plant.num_positions()

    def position_limits(self):
        return (self.plant.GetPositionLowerLimits(),
                self.plant.GetPositionUpperLimits())

    def velocity_limits(self):
        return (self.plant.GetVelocityLowerLimits(),
                self.plant.GetVelocityUpperLimits())

    def effort_limits(self) -> np.ndarray:
        return self.plant.GetEffortUpperLimits()

    def joint_names(self) -> list[str]:
        names = []
        for index in self.plant.GetJointIndices(self.arm):
            joint = self.plant.get_joint(index)
            if joint.num_positions() == 1:
                names.append(joint.name())
        return names

    def tcp_frame(self):
        return self.plant.GetFrameByName(self.tcp_frame_name)


def make_arm_control_model(*, arm_model_file: str, X_W0: RigidTransform,
                           payload_inertia_about_flange: SpatialInertia,
                           X_FlangeTcp: RigidTransform,
                           base_body_name: str = "fr3_link0",
                           flange_body_name: str = "fr3_link8",
                           tcp_frame_name: str = "tcp") -> ArmControlModel:
    """Builds the control plant: the arm, a lumped payload, a TCP frame.

    `arm_model_file` is a package:// URL or a path; `X_W0` is the pose of the
    arm's base in the world; the payload inertia is about the flange origin,
    expressed in the flange frame.
    """
    plant = MultibodyPlant(time_step=0.0)
    parser = configure_parser(Parser(plant))
    if arm_model_file.startswith("package://"):
        (arm,) = parser.AddModelsFromUrl(arm_model_file)
    else:
        (arm,) = parser.AddModels(arm_model_file)
    plant.WeldFrames(plant.world_frame(),
                     plant.GetFrameByName(base_body_name, arm), X_W0)
    flange = plant.GetBodyByName(flange_body_name, arm)
    if payload_inertia_about_flange.get_mass() > 0:
        payload = plant.AddRigidBody("end_effector_payload", arm,
                                     payload_inertia_about_flange)
        plant.WeldFrames(flange.body_frame(), payload.body_frame(),
                         RigidTransform())
    plant.AddFrame(FixedOffsetFrame(tcp_frame_name, flange.body_frame(),
                                    X_FlangeTcp))
    plant.Finalize()
    return ArmControlModel(plant=plant, arm=arm,
                           tcp_frame_name=tcp_frame_name,
                           flange_body_name=flange_body_name)


class JointImpedanceController(LeafSystem):
    """tau = K (q_d - q) + D (v_d - v) + gravity (+ Coriolis) (+ M a_d).

    Input ports: `state_estimated` (q, v of the arm), `q_desired`,
    `v_desired`, and `a_desired` (optional; zero when unconnected).
    Output ports: `actuation` (the torque, clipped to the model's effort
    limits) and `torque_unclipped` (for monitoring saturation).

    The gravity term uses the control plant (arm + payload); on hardware in
    torque mode FCI adds gravity itself, so the hardware scenario turns
    `compensate_gravity` off to add it exactly once.
    """

    def __init__(self, model: ArmControlModel,
                 config: JointImpedanceDriver = JointImpedanceDriver(),
                 compensate_gravity: bool = True):
        super().__init__()
        num_joints = model.num_joints
        for name, gains in (("stiffness", config.stiffness),
                            ("damping", config.damping)):
            if len(gains) != num_joints:
                raise ValueError(
                    f"JointImpedanceDriver.{name} has {len(gains)} entries "
                    f"but the arm has {num_joints} joints")
        self._plant = model.plant
        self._plant_context = self._plant.CreateDefaultContext()
        self._stiffness = np.asarray(config.stiffness, dtype=float)
        self._damping = np.asarray(config.damping, dtype=float)
        self._compensate_coriolis = config.compensate_coriolis
        self._feedforward_acceleration = config.feedforward_acceleration
        self._compensate_gravity = compensate_gravity
        self._effort_limits = model.effort_limits()
        self._num_joints = num_joints
        self._state = self.DeclareVectorInputPort("state_estimated",
                                                  2 * num_joints)
        self._q_desired = self.DeclareVectorInputPort("q_desired", num_joints)
        self._v_desired = self.DeclareVectorInputPort("v_desired", num_joints)
        self._a_desired = self.DeclareVectorInputPort("a_desired", num_joints)
        self.DeclareVectorOutputPort("actuation", num_joints,
                                     self._calc_actuation)
        self.DeclareVectorOutputPort("torque_unclipped", num_joints,
                                     self._calc_unclipped)

    def _calc_unclipped_torque(self, context) -> np.ndarray:
        x = self._state.Eval(context)
        q, v = x[:self._num_joints], x[self._num_joints:]
        q_desired = self._q_desired.Eval(context)
        v_desired = self._v_desired.Eval(context)
        tau = (self._stiffness * (q_desired - q)
               + self._damping * (v_desired - v))
        plant, plant_context = self._plant, self._plant_context
        plant.SetPositions(plant_context, q)
        plant.SetVelocities(plant_context, v)
        if self._compensate_gravity:
            # CalcGravityGeneralizedForces is the force gravity applies;
            # the motors must supply its opposite.
            tau -= plant.CalcGravityGeneralizedForces(plant_context)
        if self._compensate_coriolis:
            tau += plant.CalcBiasTerm(plant_context)
        if self._feedforward_acceleration and self._a_desired.HasValue(
                context):
            tau += plant.CalcMassMatrix(plant_context) @ self._a_desired.Eval(
                context)
        return tau

    def _calc_unclipped(self, context, output):
        output.SetFromVector(self._calc_unclipped_torque(context))

    def _calc_actuation(self, context, output):
        tau = self._calc_unclipped_torque(context)
        output.SetFromVector(np.clip(tau, -self._effort_limits,
                                     self._effort_limits))
