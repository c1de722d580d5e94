"""robcal.procedure."""
