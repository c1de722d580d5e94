"""The mock Universal Robots controller (RTDE 30004, dashboard 29999, script 30003).

See :mod:`robcal.mocks.devices.ur_controller.controller` (the state, the cycle, the motion) and
its ports, one module a protocol (:mod:`.rtde`, :mod:`.dashboard`, :mod:`.script`). Run it in its
own process (``robcal mock ur --host 127.0.0.N``): ``ur_rtde``'s constructors hold the GIL while
they wait for the controller, so a mock in the client's own process would never answer.
"""

from robcal.mocks.devices.ur_controller.config import UrControllerConfig, parse_version
from robcal.mocks.devices.ur_controller.controller import UrController, start_mock

__all__ = ["UrController", "UrControllerConfig", "parse_version", "start_mock"]
