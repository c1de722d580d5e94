"""Universal Robots over RTDE through ``ur_rtde`` 1.6.5 (the ``ur`` extra). Importing this
package does not import ``ur_rtde``: that happens in the driver's worker process."""

from robcal.drivers.ur_rtde.driver import INSTALL_HINT, UrRtdeOptions, UrRtdeRobot, ur_rtde_available

__all__ = ["INSTALL_HINT", "UrRtdeOptions", "UrRtdeRobot", "ur_rtde_available"]
