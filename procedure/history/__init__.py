"""The history of checks and runs: the database and its trend statistics (history) and their
report (history_report). Imports the setup and outputs rooms."""
