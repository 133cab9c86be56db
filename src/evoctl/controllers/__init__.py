"""Low-level controllers (SPEC §4): the fixed PD and torque baselines and EvoControl's PD/MLP mixture, all
behind one interface (`LowLevelController`), built by name from `CONTROLLERS`."""

from evoctl.controllers.base import (
    ControllerState,
    JointFacts,
    JointReading,
    LowLevelController,
    compute_pd_torque,
)
from evoctl.controllers.mlp import MLP_INPUTS, LowLevelMLP, MixedMLP
from evoctl.controllers.pd import ControllerBase, DeltaPD, PositionPD, StiffnessPD, VelocityPD
from evoctl.controllers.registry import (
    CONTROLLERS,
    build_controller,
    controller_names,
    controller_options,
    make_controller,
)
from evoctl.controllers.torque import DirectTorque

__all__ = [
    "CONTROLLERS",
    "MLP_INPUTS",
    "ControllerState",
    "DeltaPD",
    "DirectTorque",
    "JointFacts",
    "JointReading",
    "LowLevelController",
    "LowLevelMLP",
    "MixedMLP",
    "PositionPD",
    "ControllerBase",
    "StiffnessPD",
    "VelocityPD",
    "build_controller",
    "compute_pd_torque",
    "controller_names",
    "controller_options",
    "make_controller",
]
