"""Designing poses: the targets of every phase (generate, targets), which of them the cell allows
(reach), the predicted uncertainty of a pose set (information, design) and the identification's
A-optimal design (kindesign). Imports only the procedure's setup."""
