"""The distance meter's atmospheric correction, the Leica way (Barrel & Sears group index).

For Leica's visible-red EDM / ADM (the formula of the TPS1100/TPS1200 and TM30/TS30 manuals,
technical data "atmospheric correction ΔD1"), with p in hPa, t in °C, h in % relative humidity,
α = 1/273.15 and x = 7.5·t/(237.3 + t) + 0.7857:

    N   = 0.29535·p/(1 + α·t) − 4.126·10⁻⁴·h/(1 + α·t)·10^x     (group refractivity, ppm)
    ΔD1 = 286.338 − N                                             (correction, ppm)

A measured distance D' is corrected as D = D'·(1 + ΔD1·10⁻⁶): ΔD1 is 0 at the reference
atmosphere (12 °C, 1013.25 hPa, 60 % RH: N = 286.338 there, which fixes the constant 0.29535;
the humidity term lowers N, so more humidity raises ΔD1) and near 20 °C, 1013 hPa changes by +0.95 ppm per °C
and −0.27 ppm per hPa (the data sheets' "1 ppm per °C, 1 ppm per 3.6 hPa"). A tracker
configured with the wrong weather measures with a scale error of
``ΔD1(configured) − ΔD1(true) = N(true) − N(configured)`` ppm (the EDM's raw distance carries
N(true) − N_ref, the correction adds N_ref − N(configured)).
"""

from __future__ import annotations

_ALPHA = 1.0 / 273.15
#: ΔD1 at N = 0: the refractivity of the reference atmosphere the EDM is built for (ppm).
LEICA_REFERENCE_PPM = 286.338


def refractivity_ppm(temp_c: float, pressure_hpa: float, humidity_pct: float) -> float:
    """Group refractivity N = (n − 1)·10⁶ of air (ppm) for the distance meter."""
    t = temp_c
    x = 7.5 * t / (237.3 + t) + 0.7857
    return float(0.29535 * pressure_hpa / (1.0 + _ALPHA * t)
                 - 4.126e-4 * humidity_pct / (1.0 + _ALPHA * t) * 10.0 ** x)


def atmospheric_ppm(temp_c: float, pressure_hpa: float, humidity_pct: float) -> float:
    """Leica's atmospheric correction ΔD1 (ppm) for this air: ``286.338 − N``."""
    return LEICA_REFERENCE_PPM - refractivity_ppm(temp_c, pressure_hpa, humidity_pct)
