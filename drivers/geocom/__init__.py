"""Leica GeoCOM: declarative RPC catalogue, pure codec, and the :class:`GeoComTracker` driver."""

from robcal.drivers.geocom.driver import GeoComOptions, GeoComTracker

__all__ = ["GeoComOptions", "GeoComTracker"]
