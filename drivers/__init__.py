"""robcal.drivers."""
