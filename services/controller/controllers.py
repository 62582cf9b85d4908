"""The controller named by a configuration."""

from __future__ import annotations

import numpy as np

from services.controller.baselines import CtpidController, PpiController
from services.controller.config import ControllerConfig
from services.controller.stc import ControllerBase, StcController, StcHosmoController


def make_controller(config: ControllerConfig, q0: np.ndarray | None = None) -> ControllerBase:
    config.validate()
    if config.kind == "stc-hosmo":
        return StcHosmoController(config, q0)
    return {"stc": StcController, "ppi": PpiController, "ctpid": CtpidController}[config.kind](
        config
    )
