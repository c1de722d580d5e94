"""Commissioning a new cell (``robcal init``): survey the live devices at the operator's home,
design the procedure around it, check it, and write the site configuration."""
