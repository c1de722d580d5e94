"""CiA 402 drives on a CAN bus through canopen and python-can (``driver = "cia402-can"``)."""
