"""Running a procedure: the step plans (plans), the pre-flight before any motion (preflight), the
runner that executes and journals every step (runner), one session from devices to outputs
(session) and the simulated cell's dry-run (dryrun). The top room: imports setup, design and
outputs."""
