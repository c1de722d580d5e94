"""The simulated cell: one seeded world (:mod:`~robcal.mocks.cell.world`) and its parts.

The parts (:mod:`~robcal.mocks.cell.clock`, :mod:`~robcal.mocks.cell.faults`,
:mod:`~robcal.mocks.cell.weather`, :mod:`~robcal.mocks.cell.occlusion`,
:mod:`~robcal.mocks.cell.kinematics`, :mod:`~robcal.mocks.cell.sim_robot`,
:mod:`~robcal.mocks.cell.sim_tracker`, :mod:`~robcal.mocks.cell.monuments` and the ``[mock]``
sub-table readers of :mod:`~robcal.mocks.cell.config`) import nothing of the world that holds them:
the tracker sees the cell through the public methods of :class:`~robcal.mocks.cell.world.Cell`.
No device (:mod:`robcal.mocks.devices`) is imported here. This package imports nothing on its own,
so importing one part stays light.
"""
