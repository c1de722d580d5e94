"""Checking a stored calibration: the scheduled recalibration check (check), drift against the
reference run (drift) and the ISO 9283 pose accuracy and repeatability (iso9283). Imports the
setup, design and outputs rooms."""
