"""Sub-commands of the ``robcal`` CLI: each module defines ``register(sub, mock_sub)``."""
