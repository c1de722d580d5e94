"""Modbus TCP robots: register maps as data (``profiles/*.toml``, package data), the loader
(``profile``), the value codec (``codec``) and the ``modbus`` driver (``driver``).

Nothing is imported here, so the mock can locate the profile files without loading the driver.
"""
