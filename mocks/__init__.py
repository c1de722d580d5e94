"""robcal.mocks."""
