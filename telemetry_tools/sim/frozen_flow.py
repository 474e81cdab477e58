"""The frozen-flow simulator: scenario to blocks of OPD maps (mask applied, PTT removed)."""

from __future__ import annotations

import sys
from collections.abc import Iterator

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.optics import pupil
from telemetry_tools.optics.atmosphere import FrozenFlow
from telemetry_tools.optics.turbulence import WAVELENGTH_NM

if sys.version_info >= (3, 11):
    pass
else:  # pragma: no cover
    pass
from telemetry_tools.scenarios.frozen_flow import Scenario


def make_flow(scenario: Scenario) -> FrozenFlow:
    """The :class:`FrozenFlow` behind a scenario (raw phase, no mask, no mode removal)."""
    return FrozenFlow(scenario.layers, r0=scenario.r0, diameter=scenario.diameter,
                      n_pix=scenario.n_pix, rate=scenario.rate, seed=scenario.seed,
                      motion=scenario.motion)


# Frames per fused step / mode-removal / cast pass, chosen from the frame size so the float64
# temporaries (~1 MiB each) stay in L2 cache: 5-10x faster than whole-block passes through memory.
_PASS_ELEMENTS = 1 << 17


def _pass_frames(n_pix: int) -> int:
    """Frames per pass; a function of the geometry only, so the bytes never depend on blocking."""
    return int(min(256, max(8, _PASS_ELEMENTS // (n_pix * n_pix))))


def simulate(scenario: Scenario, block: int = 1000, truth: bool = False
             ) -> Iterator[np.ndarray] | Iterator[tuple[np.ndarray, np.ndarray]]:
    """Stream the scenario's frames as OPD maps in nm.

    Parameters
    ----------
    scenario : Scenario
    block : int
        Frames per yielded array (the last one may be shorter). The frames do not depend on it.
    truth : bool
        Yield ``(measured, truth)`` pairs: the recorded stream (with the scenario's noise) and
        the same frames without noise.

    Yields
    ------
    numpy.ndarray, float32, shape (k, n_pix, n_pix)
        OPD in nm at the pupil, zeros outside the mask, ``scenario.remove_modes`` removed over
        the valid points (in float64, before the cast), plus the scenario's measurement noise.
    """
    from telemetry_tools.optics.noise import MeasurementNoise
    from telemetry_tools.optics.screens import _one_blas_thread

    if isinstance(block, bool) or int(block) != block or block < 1:
        raise TTError(f"block must be a whole number of frames >= 1, got {block!r}")
    block = int(block)
    n = scenario.n_pix
    P = n * n
    flow = make_flow(scenario)
    mask = pupil.circular_mask(n, scenario.obstruction).ravel()
    # Modes on the whole square (zero outside the pupil), so no gather / scatter of valid points.
    basis = np.zeros((P, len(scenario.remove_modes)))
    basis[mask] = pupil.mode_basis(mask.reshape(n, n), scenario.remove_modes)
    basis_t = np.ascontiguousarray(basis.T)
    weight = mask * (WAVELENGTH_NM / (2.0 * np.pi))   # rad -> nm inside, 0 outside
    noise = None
    if scenario.noise is not None and scenario.noise.rms > 0:
        # The noise's own stream: spawn key 2^31 cannot collide with the layers' (0, 1, ...).
        seed = np.random.SeedSequence(scenario.seed, spawn_key=(1 << 31,))
        noise = MeasurementNoise(mask.reshape(n, n), basis[mask], scenario.noise.rms,
                                 scenario.noise.spectrum, seed)
    valid = np.flatnonzero(mask)
    channels = 2 if truth else 1
    sub = _pass_frames(n)
    phase = np.empty((sub, n, n))
    fit = np.empty((sub, P))
    stage = np.empty((channels, sub, P), dtype=np.float32)
    staged = 0              # frames of ``stage`` not handed out yet (its last ``staged`` rows)

    def one_pass(dst: np.ndarray) -> None:
        # Always a whole pass of ``sub`` frames (the same arithmetic, and the same noise draws,
        # for every frame count and block size).
        ph = flow.step(sub, out=phase).reshape(sub, P)
        if basis.shape[1]:
            np.matmul(ph @ basis, basis_t, out=fit)
            np.subtract(ph, fit, out=fit)
            np.multiply(fit, weight, out=fit)
        else:
            np.multiply(ph, weight, out=fit)
        if truth:
            dst[1] = fit
        if noise is not None:
            fit[:, valid] += noise.draw(sub)
        dst[0] = fit

    remaining = scenario.frames
    while remaining > 0:
        k = min(block, remaining)
        out = np.empty((channels, k, P), dtype=np.float32)
        done = 0
        # many small matrix products: one BLAS thread (threads cost more than they give here)
        with _one_blas_thread():
            while done < k:
                if staged:
                    take = min(staged, k - done)
                    out[:, done:done + take] = stage[:, sub - staged:sub - staged + take]
                    staged -= take
                elif k - done >= sub:
                    one_pass(out[:, done:done + sub])
                    take = sub
                else:
                    one_pass(stage)
                    staged = sub
                    continue
                done += take
        remaining -= k
        if truth:
            yield out[0].reshape(k, n, n), out[1].reshape(k, n, n)
        else:
            yield out[0].reshape(k, n, n)
