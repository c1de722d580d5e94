"""Writing a run's outputs: the solve and result.json (result), its file formats (formats), the
printed summary, the HTML report, the controller exports, the uncertainty budget, the kinematic
identification's section and the comparison with a dry-run's truth. Imports the setup and the
design rooms."""
