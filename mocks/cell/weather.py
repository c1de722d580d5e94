"""The air the simulated tracker measures through: :class:`Weather` and its refractivity."""

from __future__ import annotations

from dataclasses import dataclass

from robcal import geometry


@dataclass(frozen=True)
class Weather:
    """Air state: °C, hPa, % relative humidity."""

    temp_c: float = 20.0
    pressure_hpa: float = 1013.25
    humidity_pct: float = 50.0

    @property
    def temperature_c(self) -> float:
        """Alias of ``temp_c`` (the drivers' ``Environment`` spelling)."""
        return self.temp_c


def refractivity_ppm(w: Weather) -> float:
    """Group refractivity N (ppm) of this air for the distance meter
    (:func:`robcal.geometry.refractivity_ppm`, Leica's formula)."""
    return geometry.refractivity_ppm(w.temp_c, w.pressure_hpa, w.humidity_pct)


__all__ = ["Weather", "refractivity_ppm"]
