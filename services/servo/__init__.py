"""The servo room's control core: Broyden UIBVS (paper §III-D) and an analytic-Jacobian
reference, both pure step-based state machines (error, q) -> next joint target.
"""

from __future__ import annotations

from services.servo.analytic import AnalyticController
from services.servo.broyden import (
    broyden_update,
    condition_number,
    jacobian_from_probes,
    step_lambda,
)
from services.servo.controller import (
    AdaptiveGain,
    Command,
    ControllerConfig,
    ControllerState,
    Diagnostics,
    UIBVSController,
    dls_solve,
)

__all__ = [
    "AdaptiveGain",
    "AnalyticController",
    "Command",
    "ControllerConfig",
    "ControllerState",
    "Diagnostics",
    "UIBVSController",
    "broyden_update",
    "condition_number",
    "dls_solve",
    "jacobian_from_probes",
    "step_lambda",
]
