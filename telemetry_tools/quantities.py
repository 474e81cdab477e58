"""Units and frame rates of the values a user brings: what is accepted, and what it becomes.

Light (no numpy at import) so that the CLI can check its options before any work. Physical
units of optical path (nm, µm, mm, m, and phase in rad at a stated wavelength) are converted to
nm at ingest; other units (detector counts, volts, ADU) cannot be converted without a
calibration, so the values keep them and every table, JSON, figure and recording says so.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from telemetry_tools.errors import TTError

#: nm of optical path per unit.
LENGTH_NM = {"nm": 1.0, "um": 1e3, "mm": 1e6, "m": 1e9}
_LENGTH_ALIASES = {"nm": "nm", "nanometer": "nm", "nanometers": "nm", "nanometre": "nm",
                   "nanometres": "nm", "um": "um", "µm": "um", "μm": "um", "micron": "um",
                   "microns": "um", "mm": "mm", "m": "m", "meter": "m", "meters": "m",
                   "metre": "m", "metres": "m"}
#: Units without a known scale to nm (kept as the label of the values).
#: (Slopes in arcsec or pixels are angles, not phase: labelled, never turned into nm.)
ARBITRARY = {"counts": "counts", "count": "counts", "adu": "adu", "dn": "DN", "v": "V",
             "volt": "V", "volts": "V", "arcsec": "arcsec", "pix": "pix", "px": "pix",
             "pixel": "pix", "pixels": "pix"}
ACCEPTED = "nm, um (µm), mm, m, rad@WAVELENGTH (e.g. rad@1650nm, or rad with --wavelength NM), " \
           "counts, adu, DN, V, arcsec, pix"

#: Frame rates whose period is representable as int64 nanoseconds with >= 1 ns resolution and
#: leaves room for a long log (1e-6 Hz: one frame every 11.6 days; 1e9 Hz: 1 ns per frame).
RATE_MIN_HZ = 1e-6
RATE_MAX_HZ = 1e9
_INT64_MAX = 2**63 - 1


@dataclass(frozen=True)
class Units:
    """What a unit string means: ``label`` of the stored values, ``to_nm`` scale or None."""

    given: str          # as the user (or the file) wrote it, e.g. "rad@1650nm"
    label: str          # units of the values after ingest: "nm" when converted, else e.g. "V"
    to_nm: float | None  # multiply by this to get nm of OPD (None: not a physical length)
    description: str    # e.g. "rad of phase at 1650 nm"
    wavelength_nm: float | None = None  # for rad

    @property
    def converted(self) -> bool:
        return self.to_nm is not None and self.to_nm != 1.0


def _wavelength_nm(text: str) -> float:
    """``"1650nm"``, ``"1.65um"``, ``"1650"`` (nm) -> 1650.0."""
    m = re.fullmatch(r"\s*([0-9.eE+-]+)\s*([a-zA-Zµμ]*)\s*", text)
    unit = (m.group(2) if m else "").lower() or "nm"
    try:
        value = float(m.group(1)) if m else math.nan
    except ValueError:
        value = math.nan
    if unit not in _LENGTH_ALIASES or not (math.isfinite(value) and value > 0):
        raise TTError(f"wavelength {text!r} is not a positive length (e.g. 1650nm or 1.65um)")
    nm = value * LENGTH_NM[_LENGTH_ALIASES[unit]]
    if not 1.0 <= nm <= 1e6:
        raise TTError(f"wavelength {text!r} = {nm:g} nm is outside 1 nm .. 1 mm")
    return nm


def parse_units(text: str, wavelength_nm: float | None = None, *, strict: bool = True) -> Units:
    """Parse a unit string: a length, ``rad@λ`` (or ``rad`` with ``wavelength_nm``), or an
    arbitrary unit (counts, adu, V).

    ``strict=False`` (units a file records) keeps an unknown unit as an unconverted label
    instead of refusing it.
    """
    given = str(text).strip()
    key = given.lower()
    rad = re.fullmatch(r"rad(?:ians?)?\s*(?:@(.*))?", given, flags=re.IGNORECASE)
    if rad:
        if rad.group(1) is not None:
            if wavelength_nm is not None:
                raise TTError(f"units {given!r} state a wavelength; drop --wavelength")
            wl = _wavelength_nm(rad.group(1))
        elif wavelength_nm is not None:
            wl = _wavelength_nm(f"{wavelength_nm!r}nm")
        else:
            raise TTError(f"units {given!r} need a wavelength: give --units rad@1650nm, or "
                          "--units rad --wavelength 1650 (nm)")
        return Units(given, "nm", wl / (2.0 * math.pi), f"rad of phase at {wl:g} nm", wl)
    if wavelength_nm is not None:
        raise TTError(f"--wavelength applies to units in rad only (units {given!r})")
    if key in _LENGTH_ALIASES:
        u = _LENGTH_ALIASES[key]
        return Units(given, "nm", LENGTH_NM[u], f"{u} of optical path")
    if key in ARBITRARY:
        return Units(given, ARBITRARY[key], None, f"{ARBITRARY[key]} (no known scale to nm)")
    if not strict and given:
        return Units(given, given, None, f"{given} (not a unit tt converts)")
    raise TTError(f"unknown units {given!r}; accepted: {ACCEPTED}")


def parse_rate_hz(value: object, where: str) -> float:
    """A frame rate from a number or a numeric string (``"1000"``, ``"1000 Hz"``); one line if
    it is neither."""
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    if isinstance(value, str):
        text = value.strip()
        if text.lower().endswith("hz"):
            text = text[:-2].strip()
        try:
            return float(text)
        except ValueError:
            raise TTError(f"{where} is {value!r}, not a number of frames per second; give "
                          "--rate HZ") from None
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise TTError(f"{where} is {value!r}, not a number of frames per second; give "
                      "--rate HZ") from None


def check_rate_hz(rate: float, what: str = "--rate", frames: int | None = None) -> float:
    """``rate`` if its frame period fits int64 nanoseconds (>= 1 ns, and ``frames`` of them);
    else one line with the accepted range."""
    r = float(rate)
    if not (math.isfinite(r) and RATE_MIN_HZ <= r <= RATE_MAX_HZ):
        raise TTError(f"{what} must be a positive number of frames per second between "
                      f"{RATE_MIN_HZ:g} and {RATE_MAX_HZ:g} (log times are int64 ns with 1 ns resolution), got {rate:g}")
    if frames is not None and frames > 1 and (frames - 1) * (1e9 / r) > _INT64_MAX:
        raise TTError(f"{frames:,} frames at {what} = {r:g} Hz span more than the 292 years "
                      "that int64 ns log times can hold; raise the rate")
    return r
