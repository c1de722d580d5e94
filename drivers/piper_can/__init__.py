"""The AgileX PiPER's controller over CAN through python-can (``driver = "piper-can"``)."""
