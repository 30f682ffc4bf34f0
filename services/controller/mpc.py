"""The controller's public entry: the names the node, the evaluation and the tests use, from the modules of its parts.

    layout       ProblemLayout, StageWeights, stage_weights: the QP's variables and rows
    costs        Reference, PoseTracking, DecayRateCost (tracking_cost, decay_rate_cost)
    barriers     SphereBarrier, PathBarrier, CapsuleBarrier (cbf_rows)
    limits       JointBox, VelocityBox, AccelerationBox, DecayRateBox (joint_box_step)
    fallbacks    Braking, SoftBarriers (braking_command)
    linearisation, assemble, parts, controller: the memory, the pure assembly, the composition, FasmController

Each module's docstring gives its part's mathematics.
"""

from fasm.controller.barriers import CapsuleBarrier, PathBarrier, SphereBarrier, cbf_rows
from fasm.controller.controller import ControlStep, FasmController, StepDiagnostics, compile_kernels
from fasm.controller.costs import Reference, decay_rate_cost, tracking_cost
from fasm.controller.fallbacks import PATH_SLACK_PRICE, SPHERE_SLACK_PRICE, SoftBarriers, braking_command
from fasm.controller.layout import ProblemLayout, StageWeights, stage_weights
from fasm.controller.limits import joint_box_step

__all__ = [
    "PATH_SLACK_PRICE", "SPHERE_SLACK_PRICE", "CapsuleBarrier", "ControlStep", "FasmController", "PathBarrier",
    "ProblemLayout", "Reference", "SphereBarrier", "StageWeights", "SoftBarriers", "StepDiagnostics", "braking_command", "cbf_rows",
    "compile_kernels", "decay_rate_cost", "joint_box_step", "stage_weights", "tracking_cost",
]
