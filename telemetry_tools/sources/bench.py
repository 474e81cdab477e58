"""A closed-loop AO bench emulator (SEAL-like) and its ``tt ingest`` adapter.

The bench (numerical core, explicit stepping objects)
-----------------------------------------------------
- :class:`DeformableMirror`: ``actuators`` across a circular pupil (448 valid at 24 across),
  Gaussian influence functions with ``coupling`` (the surface at a neighbour, 0.15-0.3 for a
  MEMS), sampled on a ``pupil_pixels`` grid (2 px per actuator at 48). One command unit gives
  1 nm of OPD at the actuator, so commands are in nm.
- :class:`ShackHartmann`: ``subapertures`` across (20: 316 valid, 632 slopes), geometric
  slopes = the mean OPD gradient over each square sub-aperture times its width (nm), exact for
  Gaussian influence functions (closed form with ``erf``), x slopes then y slopes; Gaussian
  measurement noise ``noise_nm`` per slope from the seed.
- interaction matrix by push-pull poking of every actuator through the sensor model, control
  matrix by Tikhonov inversion ``R = (DᵀD + λI)⁻¹Dᵀ`` with ``λ = regularisation · max eig(DᵀD)``.
- an integrator (gain 0.2) with a latency of 2 frames (fractional allowed: 2.3 frames means
  the shape on the mirror is 0.7 of the command two frames old plus 0.3 of the one three frames
  old), see :mod:`telemetry_tools.control.closed_loop`.
- turbulence as on SEAL: frozen flow (``sources.atmosphere.FrozenFlow``, D/r0 = 100, 10 m/s)
  sampled at the actuators, piston/tip/tilt removed and scaled by ``opd_scale`` into the DM's
  linear range, then put on the same DM; so the truth is exactly a DM command ``x(t)`` and the
  WFS sees ``D (x − c_a) + noise``.

Turbulence and noise do not depend on the loop, so they are generated in blocks with matrix
products; only the loop recursion is sequential (mode by mode for the integrator, see
``ClosedLoop``).

The ``tt ingest`` adapter
-------------------------
:func:`ingest_bench` runs a ``type = "bench"`` scenario into an open ``LogWriter``:
``/wfs/slopes``, ``/dm/commands``, ``/truth/dm_projection`` (``x``), ``/truth/phase`` (the
turbulence on the pupil grid, optional), ``/pol/commands`` (POL rebuilt from the recorded streams
with the latency estimated from them), attachments ``interaction_matrix.npy``,
``control_matrix.npy``, ``influence_functions.npy``, ``pupil_mask.npy``,
``actuator_mask.npy``, ``subaperture_mask.npy``. Frames dropped by the scenario's ``[record]``
options are missing from every channel (the loop itself keeps running).
"""

from __future__ import annotations

import copy
import hashlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from telemetry_tools.control.closed_loop import (
    ClosedLoop,
    ClosedLoopCheck,
    Controller,
    IntegratorController,
    split_latency,
)
from telemetry_tools.errors import TTError
from telemetry_tools.sources.atmosphere import WAVELENGTH_NM
from telemetry_tools.sources.pupil import circular_mask

# ---------------------------------------------------------------------------- geometry


class DeformableMirror:
    """A square grid of actuators with Gaussian influence functions; the valid ones in the pupil.

    Parameters
    ----------
    actuators : int
        Actuators across the pupil diameter (pitch = diameter / actuators).
    coupling : float
        Influence-function value at the neighbouring actuator, in (0, 1).
    pupil_pixels : int
        Samples across the pupil of the grid the influence functions are sampled on.
    diameter : float
        Pupil diameter, m.

    Attributes
    ----------
    actuator_mask_ : bool (actuators, actuators)
        Valid actuators (centres inside the pupil circle; 448 at 24 across).
    positions_ : (m, 2)
        ``(x, y)`` of the valid actuators, m, row-major over the mask.
    sigma_ : float
        Gaussian width, m (``pitch / sqrt(−2 ln coupling)``).
    pupil_mask_ : bool (pupil_pixels, pupil_pixels)
    """

    def __init__(self, actuators: int = 24, coupling: float = 0.2, pupil_pixels: int = 48,
                 diameter: float = 10.0) -> None:
        self.actuators = int(actuators)
        self.coupling = float(coupling)
        self.pupil_pixels = int(pupil_pixels)
        self.diameter = float(diameter)
        if self.actuators < 2:
            raise TTError(f"dm.actuators must be >= 2, got {actuators!r}")
        if not 0.0 < self.coupling < 1.0:
            raise TTError(f"dm.coupling must be between 0 and 1 (a MEMS is 0.15-0.3), got "
                          f"{coupling!r}")
        if self.pupil_pixels < self.actuators:
            raise TTError(f"dm.pupil_pixels ({pupil_pixels}) must be >= dm.actuators "
                          f"({actuators}); 2-3 pixels per actuator is usual")
        self.pitch_ = self.diameter / self.actuators
        self.sigma_ = self.pitch_ / math.sqrt(-2.0 * math.log(self.coupling))
        self.actuator_mask_ = circular_mask(self.actuators)
        c = (np.arange(self.actuators) - (self.actuators - 1) / 2.0) * self.pitch_
        yy, xx = np.meshgrid(c, c, indexing="ij")
        self.positions_ = np.stack([xx[self.actuator_mask_], yy[self.actuator_mask_]], axis=1)
        self.n_actuators = int(self.positions_.shape[0])
        self.pupil_mask_ = circular_mask(self.pupil_pixels)

    def influence_functions(self) -> np.ndarray:
        """Surfaces of unit pokes on the pupil grid, (m, pupil_pixels, pupil_pixels), nm per nm."""
        n = self.pupil_pixels
        px = (np.arange(n) - (n - 1) / 2.0) * (self.diameter / n)
        gx = np.exp(-(px[None, :] - self.positions_[:, 0:1]) ** 2 / (2 * self.sigma_ ** 2))
        gy = np.exp(-(px[None, :] - self.positions_[:, 1:2]) ** 2 / (2 * self.sigma_ ** 2))
        return gy[:, :, None] * gx[:, None, :]          # separable Gaussian, rows = y


class ShackHartmann:
    """A geometric Shack-Hartmann sensor: mean OPD gradient over each square sub-aperture.

    Parameters
    ----------
    subapertures : int
        Sub-apertures across the pupil diameter.
    diameter : float
        Pupil diameter, m.
    min_illumination : float
        A sub-aperture is valid when at least this fraction of it is inside the pupil.

    Attributes
    ----------
    subaperture_mask_ : bool (subapertures, subapertures)
    n_valid : int
        Valid sub-apertures; there are ``2 * n_valid`` slopes (all x, then all y).
    """

    def __init__(self, subapertures: int = 20, diameter: float = 10.0,
                 min_illumination: float = 0.5) -> None:
        self.subapertures = int(subapertures)
        self.diameter = float(diameter)
        self.min_illumination = float(min_illumination)
        if self.subapertures < 2:
            raise TTError(f"wfs.subapertures must be >= 2, got {subapertures!r}")
        if not 0.0 < self.min_illumination <= 1.0:
            raise TTError(f"wfs.min_illumination must be in (0, 1], got {min_illumination!r}")
        ns = self.subapertures
        self.size_ = self.diameter / ns
        q = 32                                   # sub-samples per side for the illuminated area
        u = (np.arange(ns * q) + 0.5) / (ns * q) * self.diameter - self.diameter / 2
        yy, xx = np.meshgrid(u, u, indexing="ij")
        inside = (np.hypot(xx, yy) <= self.diameter / 2).reshape(ns, q, ns, q)
        self.illumination_ = inside.mean(axis=(1, 3))
        self.subaperture_mask_ = self.illumination_ >= self.min_illumination - 1e-12
        self.n_valid = int(self.subaperture_mask_.sum())
        edges = -self.diameter / 2 + np.arange(ns + 1) * self.size_
        iy, ix = np.nonzero(self.subaperture_mask_)
        self.x0_, self.x1_ = edges[ix], edges[ix + 1]
        self.y0_, self.y1_ = edges[iy], edges[iy + 1]

    @property
    def n_slopes(self) -> int:
        return 2 * self.n_valid

    def response(self, dm: DeformableMirror) -> np.ndarray:
        """Exact slopes of each unit poke, (n_slopes, m): the sensor model for DM shapes.

        For ``g(u) = exp(−u²/2σ²)`` the x slope of sub-aperture ``[x0, x1] × [y0, y1]`` is
        ``(1/s) ∫ [W(x1, y) − W(x0, y)] dy = (1/s) (g(x1 − a) − g(x0 − a)) ∫ g(y − b) dy``.
        """
        from scipy.special import erf

        s, sig = self.size_, dm.sigma_
        a = dm.positions_[:, 0][None, :]
        b = dm.positions_[:, 1][None, :]

        def g(u):
            return np.exp(-u * u / (2 * sig * sig))

        def gint(lo, hi):
            k = sig * math.sqrt(2.0)
            return sig * math.sqrt(math.pi / 2.0) * (erf(hi / k) - erf(lo / k))

        x0, x1 = self.x0_[:, None], self.x1_[:, None]
        y0, y1 = self.y0_[:, None], self.y1_[:, None]
        sx = (g(x1 - a) - g(x0 - a)) * gint(y0 - b, y1 - b) / s
        sy = (g(y1 - b) - g(y0 - b)) * gint(x0 - a, x1 - a) / s
        return np.concatenate([sx, sy], axis=0)


def poke_interaction_matrix(response: np.ndarray, amplitude: float = 50.0) -> np.ndarray:
    """Interaction matrix by push-pull poking every actuator through a sensor model.

    ``response`` is the noise-free sensor (slopes per unit command); each actuator is pushed and
    pulled by ``amplitude`` nm (all pokes in one product) and the slopes differenced.
    """
    m = response.shape[1]
    pokes = amplitude * np.eye(m)
    push = pokes @ response.T
    pull = -pokes @ response.T
    return ((push - pull) / (2.0 * amplitude)).T


def tikhonov_control_matrix(interaction_matrix: np.ndarray, regularisation: float
                            ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """``R = (DᵀD + λI)⁻¹Dᵀ`` with ``λ = regularisation · max eig(DᵀD)``; also ``(V, μ)``.

    ``R D = V diag(μ) Vᵀ`` with ``μ = σ²/(σ² + λ)``: the modes the loop runs in.
    """
    from telemetry_tools.control.closed_loop import _eigh_1thread

    D = np.asarray(interaction_matrix, dtype=np.float64)
    w, V = _eigh_1thread(D.T @ D)
    w = np.clip(w, 0.0, None)
    lam = float(regularisation) * float(w.max())
    if lam <= 0 and w.min() <= 0:
        raise TTError("the interaction matrix is singular; give control.regularisation > 0")
    R = (V / (w + lam)) @ V.T @ D.T
    return R, (V, w / (w + lam))


# ---------------------------------------------------------------------------- scenario

_SECTIONS: dict[str, dict[str, tuple[type | tuple[type, ...], Any]]] = {
    "": {"type": (str, "bench"), "name": (str, "bench"), "seed": (int, 1),
         "frames": (int, 70_000), "rate_hz": ((int, float), 1000.0),
         "description": (str, "")},
    "atmosphere": {"r0": ((int, float), 0.1), "diameter": ((int, float), 10.0),
                   "opd_scale": ((int, float), 0.1), "remove_ptt": (bool, True),
                   "layers": (list, None)},
    "layer": {"r0": ((int, float), None), "weight": ((int, float), None),
              "L0": ((int, float), math.inf), "speed": ((int, float), 10.0),
              "direction": ((int, float), 0.0), "altitude": ((int, float), 0.0)},
    "dm": {"actuators": (int, 24), "coupling": ((int, float), 0.2),
           "pupil_pixels": (int, 48)},
    "wfs": {"subapertures": (int, 20), "min_illumination": ((int, float), 0.5),
            "noise_nm": ((int, float), 1.0)},
    "control": {"gain": ((int, float), 0.2), "leak": ((int, float), 0.0),
                "latency": ((int, float), 2.0), "regularisation": ((int, float), 1e-3)},
    "record": {"truth_phase": (bool, False), "drop_frames": (list, []),
               "drop_rate": ((int, float), 0.0), "block": (int, 4096)},
}


@dataclass(frozen=True)
class BenchScenario:
    """A parsed ``type = "bench"`` scenario (see ``sample_data/bench_seal.toml`` for the keys)."""

    name: str = "bench"
    seed: int = 1
    frames: int = 70_000
    rate_hz: float = 1000.0
    r0: float = 0.1
    diameter: float = 10.0
    opd_scale: float = 0.1
    remove_ptt: bool = True
    layers: tuple = ()
    actuators: int = 24
    coupling: float = 0.2
    pupil_pixels: int = 48
    subapertures: int = 20
    min_illumination: float = 0.5
    noise_nm: float = 1.0
    gain: float = 0.2
    leak: float = 0.0
    latency: float = 2.0
    regularisation: float = 1e-3
    truth_phase: bool = False
    drop_frames: tuple = ()
    drop_rate: float = 0.0
    block: int = 4096
    description: str = ""
    toml_text: str = field(default="", repr=False)
    source_file: str = ""

    def replace(self, **changes: Any) -> BenchScenario:
        """A copy with some fields changed (validated again)."""
        import dataclasses

        new = dataclasses.replace(self, **changes)
        _validate(new)
        return new


def _check_type(section: str, key: str, value: Any, types) -> None:
    where = f"{section}.{key}" if section else key
    if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise TTError(f"bench scenario key {where} must be a number, got {value!r}")
    if not isinstance(value, types):
        want = types.__name__ if isinstance(types, type) else " or ".join(t.__name__ for t in types)
        raise TTError(f"bench scenario key {where} must be {want}, got {value!r}")


def _table(doc: dict, section: str, label: str) -> dict:
    from telemetry_tools.sources.simulate import unknown_key

    allowed = _SECTIONS[section]
    for key, value in doc.items():
        if key not in allowed:
            where = f"[{section}]" if section else "the top level"
            raise unknown_key(label, key, where, tuple(sorted(allowed)))
        _check_type(section, key, value, allowed[key][0])
    return {k: doc.get(k, d) for k, (_, d) in allowed.items()}


def _validate(sc: BenchScenario) -> None:
    def pos(name, v, allow_zero=False):
        ok = math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
        if not ok:
            raise TTError(f"bench scenario key {name} must be "
                          f"{'>= 0' if allow_zero else '> 0'}, got {v!r}")

    if sc.frames < 1:
        raise TTError(f"bench scenario key frames must be >= 1, got {sc.frames}")
    if sc.seed < 0:
        raise TTError(f"bench scenario key seed must be >= 0, got {sc.seed}")
    pos("rate_hz", sc.rate_hz)
    from telemetry_tools.quantities import check_rate_hz

    check_rate_hz(sc.rate_hz, "bench scenario key rate_hz", sc.frames)
    pos("atmosphere.r0", sc.r0)
    pos("atmosphere.diameter", sc.diameter)
    pos("atmosphere.opd_scale", sc.opd_scale)
    pos("wfs.noise_nm", sc.noise_nm, allow_zero=True)
    pos("control.gain", sc.gain, allow_zero=True)
    pos("control.regularisation", sc.regularisation, allow_zero=True)
    if not 0.0 < sc.coupling < 1.0:
        raise TTError(f"bench scenario key dm.coupling must be between 0 and 1 (a MEMS is "
                      f"0.15-0.3), got {sc.coupling}")
    if sc.actuators < 2 or sc.subapertures < 2:
        raise TTError(f"bench scenario keys dm.actuators and wfs.subapertures must be >= 2, got "
                      f"{sc.actuators} and {sc.subapertures}")
    if sc.pupil_pixels < sc.actuators:
        raise TTError(f"bench scenario key dm.pupil_pixels ({sc.pupil_pixels}) must be >= "
                      f"dm.actuators ({sc.actuators})")
    if not 0.0 <= sc.leak <= 1.0:
        raise TTError(f"bench scenario key control.leak must be in [0, 1], got {sc.leak}")
    if not (math.isfinite(sc.latency) and 1.0 <= sc.latency <= 20.0):
        raise TTError(f"bench scenario key control.latency must be between 1 and 20 frames, got "
                      f"{sc.latency}")
    if not 0.0 <= sc.drop_rate < 1.0:
        raise TTError(f"bench scenario key record.drop_rate must be in [0, 1), got "
                      f"{sc.drop_rate}")
    if sc.block < 1:
        raise TTError(f"bench scenario key record.block must be >= 1, got {sc.block}")
    for item in sc.drop_frames:
        if (not isinstance(item, (list, tuple)) or len(item) != 2
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in item)
                or item[0] < 0 or item[1] < 1):
            raise TTError(f"bench scenario key record.drop_frames must be a list of [first, count] "
                          f"pairs of whole numbers (first >= 0, count >= 1), got {item!r}")
    if not sc.layers:
        raise TTError("bench scenario needs at least one [[atmosphere.layers]] table")


def load_bench_scenario(source: str | os.PathLike[str]) -> BenchScenario:
    """Parse and validate a bench scenario from a TOML path or TOML text.

    Unknown keys, wrong types and out-of-range values raise TTError naming the key.
    """
    from telemetry_tools.sources.simulate import parse_scenario, read_scenario

    text, label, path = read_scenario(source)
    doc = parse_scenario(text, label)
    top = {k: v for k, v in doc.items() if not isinstance(v, dict)}
    for k, v in doc.items():
        if isinstance(v, dict) and (k not in _SECTIONS or k in ("layer", "")):
            raise TTError(f"unknown table [{k}] in the bench scenario; known tables: atmosphere, "
                          "dm, wfs, control, record")
    head = _table(top, "", label)
    if head["type"] != "bench":
        raise TTError(f"scenario type is {head['type']!r}, not 'bench'; this loader reads "
                      "type = \"bench\" scenarios")
    atm = _table(doc.get("atmosphere", {}), "atmosphere", label)
    dm = _table(doc.get("dm", {}), "dm", label)
    wfs = _table(doc.get("wfs", {}), "wfs", label)
    ctl = _table(doc.get("control", {}), "control", label)
    rec = _table(doc.get("record", {}), "record", label)
    from telemetry_tools.sources.atmosphere import Layer

    layers_doc = atm["layers"] if atm["layers"] is not None else [{}]
    layers = []
    for i, ly in enumerate(layers_doc):
        if not isinstance(ly, dict):
            raise TTError(f"bench scenario atmosphere.layers[{i}] must be a table")
        vals = _table(ly, "layer", label)
        layers.append(Layer(**vals))
    sc = BenchScenario(
        name=head["name"], seed=head["seed"], frames=head["frames"],
        rate_hz=float(head["rate_hz"]), description=head["description"],
        r0=float(atm["r0"]),
        diameter=float(atm["diameter"]), opd_scale=float(atm["opd_scale"]),
        remove_ptt=atm["remove_ptt"], layers=tuple(layers),
        actuators=dm["actuators"], coupling=float(dm["coupling"]),
        pupil_pixels=dm["pupil_pixels"], subapertures=wfs["subapertures"],
        min_illumination=float(wfs["min_illumination"]), noise_nm=float(wfs["noise_nm"]),
        gain=float(ctl["gain"]), leak=float(ctl["leak"]), latency=float(ctl["latency"]),
        regularisation=float(ctl["regularisation"]), truth_phase=rec["truth_phase"],
        drop_frames=tuple(tuple(x) if isinstance(x, list) else x for x in rec["drop_frames"]),
        drop_rate=float(rec["drop_rate"]), block=rec["block"], toml_text=text,
        source_file=path or "")
    _validate(sc)
    return sc


def default_bench_path() -> Path:
    """The shipped SEAL-like bench scenario, ``sample_data/bench_seal.toml``."""
    from importlib import resources

    return Path(str(resources.files("telemetry_tools.sample_data") / "bench_seal.toml"))


# ---------------------------------------------------------------------------- the bench


@dataclass
class BenchBlock:
    """``k`` consecutive frames of a bench run (all frames; ``recorded`` marks those kept)."""

    frames: np.ndarray
    """Frame numbers (k,) int64."""
    slopes: np.ndarray
    """WFS measurements (k, n_slopes), nm."""
    commands: np.ndarray
    """Commands computed from each exposure (k, m), nm."""
    truth: np.ndarray
    """Turbulence put on the DM, actuator space (k, m): the true DM projection."""
    recorded: np.ndarray
    """Bool (k,): False for frames the recorder drops."""
    loop_block: Any = None

    @property
    def applied(self) -> np.ndarray:
        """Shape on the mirror during each exposure (k, m) (computed on first access)."""
        return self.loop_block.applied


class Bench:
    """The emulated bench, stepped explicitly: ``step(k)`` runs ``k`` more frames of the loop.

    Parameters
    ----------
    scenario : BenchScenario
        Geometry, turbulence, noise, controller and recording options.

    Attributes
    ----------
    dm : DeformableMirror
    wfs : ShackHartmann
    interaction_matrix : (n_slopes, m)
    control_matrix : (m, n_slopes)
    loop : ClosedLoop
    controller : Controller
        The integrator by default; pass another to :meth:`step`.
    frame : int
        Next frame number.
    """

    def __init__(self, scenario: BenchScenario) -> None:
        from telemetry_tools.sources.atmosphere import FrozenFlow
        from telemetry_tools.sources.pupil import mode_basis

        _validate(scenario)
        self.scenario = sc = scenario
        self.dm = DeformableMirror(sc.actuators, sc.coupling, sc.pupil_pixels, sc.diameter)
        self.wfs = ShackHartmann(sc.subapertures, sc.diameter, sc.min_illumination)
        self.interaction_matrix = poke_interaction_matrix(self.wfs.response(self.dm))
        self.control_matrix, modes = tikhonov_control_matrix(self.interaction_matrix,
                                                             sc.regularisation)
        self.loop = ClosedLoop(self.interaction_matrix, self.control_matrix, sc.latency,
                               modes=modes)
        self.controller: Controller = IntegratorController(sc.gain, sc.leak)
        self.m = self.dm.n_actuators
        self.n_slopes = self.wfs.n_slopes
        ss = np.random.SeedSequence(sc.seed)
        turb_seed, noise_seed, drop_seed = ss.spawn(3)
        own_r0 = all(ly.r0 is not None for ly in sc.layers)
        self._flow = FrozenFlow(list(sc.layers), r0=None if own_r0 else sc.r0,
                                diameter=sc.diameter, n_pix=sc.actuators, rate=sc.rate_hz,
                                seed=turb_seed)
        self._noise_rng = np.random.default_rng(noise_seed)
        self._drop_rng = np.random.default_rng(drop_seed)
        self._ptt = mode_basis(self.dm.actuator_mask_) if sc.remove_ptt else None
        self._act_idx = np.flatnonzero(self.dm.actuator_mask_.ravel())
        # rad at 500 nm -> nm of OPD, then into the DM's linear range.
        self._scale = WAVELENGTH_NM / (2.0 * math.pi) * sc.opd_scale
        self.frame = 0

    # -- LoopPlant protocol (used by control.closed_loop.closed_loop_check)

    def disturbance(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Next ``k`` frames of turbulence ``x (k, m)`` (nm on the DM) and slope noise (k, n_s)."""
        phase = self._flow.step(k)
        # Column selection can return a non-C-contiguous array, which made every later matrix
        # product 10x slower.
        x = np.ascontiguousarray(phase.reshape(k, -1)[:, self._act_idx])
        if self._ptt is not None:
            x -= (x @ self._ptt) @ self._ptt.T
        x *= self._scale
        noise = self._noise_rng.standard_normal((k, self.n_slopes))
        noise *= self.scenario.noise_nm
        self.frame += k
        return x, noise

    def copy(self) -> Bench:
        """An independent bench with the same state (same future turbulence and noise)."""
        new = copy.copy(self)
        new._flow = copy.deepcopy(self._flow)
        new._noise_rng = copy.deepcopy(self._noise_rng)
        new._drop_rng = copy.deepcopy(self._drop_rng)
        new.loop = self.loop.copy()
        new.controller = copy.deepcopy(self.controller)
        return new

    def _dropped(self, frames: np.ndarray) -> np.ndarray:
        keep = np.ones(frames.size, dtype=bool)
        for first, count in self.scenario.drop_frames:
            keep &= ~((frames >= first) & (frames < first + count))
        if self.scenario.drop_rate > 0:
            keep &= self._drop_rng.random(frames.size) >= self.scenario.drop_rate
        return keep

    def step(self, k: int, controller: Controller | None = None) -> BenchBlock:
        """Run ``k`` frames of the closed loop (default controller: the integrator)."""
        if isinstance(k, bool) or int(k) != k or k < 1:
            raise TTError(f"step needs a whole number of frames >= 1, got {k!r}")
        k = int(k)
        f0 = self.frame
        x, noise = self.disturbance(k)
        blk = self.loop.run_disturbance(x, noise, controller or self.controller)
        frames = np.arange(f0, f0 + k, dtype=np.int64)
        return BenchBlock(frames=frames, slopes=blk.slopes, commands=blk.commands, truth=x,
                          recorded=self._dropped(frames), loop_block=blk)

    # -- conversions

    def influence_functions(self) -> np.ndarray:
        """(m, pupil_pixels, pupil_pixels) float64, nm per command nm."""
        return self.dm.influence_functions()

    def metric(self):
        """``pol.DMMetric`` of this DM over its pupil (nm RMS, piston removed)."""
        from telemetry_tools.control.pol import DMMetric

        return DMMetric(self.influence_functions(), self.dm.pupil_mask_)


# ---------------------------------------------------------------------------- ingest


def scenario_metadata(sc: BenchScenario, bench: Bench | None = None) -> dict[str, str]:
    """The ``bench`` metadata record: the bench's physical and loop parameters (strings)."""
    b = bench or Bench(sc)
    return {
        "actuators_across": str(sc.actuators), "n_actuators": str(b.m),
        "coupling": repr(sc.coupling), "pupil_pixels": str(sc.pupil_pixels),
        "subapertures_across": str(sc.subapertures), "n_subapertures": str(b.wfs.n_valid),
        "n_slopes": str(b.n_slopes), "noise_nm": repr(sc.noise_nm),
        "gain": repr(sc.gain), "leak": repr(sc.leak), "latency_frames": repr(sc.latency),
        "regularisation": repr(sc.regularisation), "opd_scale": repr(sc.opd_scale),
        "r0_m": repr(b._flow.r0_), "diameter_m": repr(sc.diameter),
        "layers": ";".join(f"speed={ly.speed},direction={ly.direction},L0={ly.L0}"
                           for ly in sc.layers),
        "command_units": "nm (OPD at the actuator per command unit)",
        "slope_units": "nm (mean OPD gradient x sub-aperture width)",
        "drop_frames": repr([list(x) for x in sc.drop_frames]), "drop_rate": repr(sc.drop_rate),
    }


def _progress(progress: Any, total: int):
    from telemetry_tools.progress import Progress

    if progress is None or isinstance(progress, bool):
        return Progress(total, "bench", quiet=progress is not False), True
    return progress, False


def ingest_bench(scenario_path: str | os.PathLike[str] | BenchScenario, writer: Any,
                 progress: Any = None, *, estimate_frames: int = 20_000) -> dict[str, str]:
    """Run a bench scenario and write its telemetry into an open ``LogWriter``.

    Parameters
    ----------
    scenario_path : path, TOML text or BenchScenario
        A ``type = "bench"`` scenario.
    writer : telemetry_tools.log.writer.LogWriter
        Open writer; not finished here (the caller owns it).
    progress : Progress, bool or None
        A ``Progress`` to update (frames), or ``quiet`` as a bool (None: quiet).
    estimate_frames : int
        Leading frames held back to estimate the latency before ``/pol/commands`` is written.

    Returns
    -------
    dict
        The ``telemetry_tools`` metadata record written (strings).
    """
    from telemetry_tools import __version__
    from telemetry_tools.control import pol as polmod

    sc = scenario_path if isinstance(scenario_path, BenchScenario) else \
        load_bench_scenario(scenario_path)
    bench = Bench(sc)
    m, ns, npx = bench.m, bench.n_slopes, sc.pupil_pixels
    dt_ns = 1e9 / sc.rate_hz
    IF = bench.influence_functions()
    meta = {
        "schema_version": "1", "rate_hz": repr(float(sc.rate_hz)), "units": "nm",
        "wavelength_nm": repr(WAVELENGTH_NM), "diameter_m": repr(float(sc.diameter)),
        "lag_frames": str(max(1, int(round(sc.latency)))), "n_pix": str(npx),
        "obstruction": "0.0", "source": "bench", "scenario_toml": sc.toml_text,
        "seed": str(sc.seed), "source_file": sc.source_file,
        "source_sha256": hashlib.sha256(sc.toml_text.encode()).hexdigest(),
        "created_by": f"telemetry_tools {__version__}", "scenario_name": sc.name,
        "loop": "closed", "frames_simulated": str(sc.frames),
    }
    bmeta = scenario_metadata(sc, bench)
    writer.add_array_attachment("interaction_matrix.npy",
                                bench.interaction_matrix.astype(np.float32))
    writer.add_array_attachment("control_matrix.npy", bench.control_matrix.astype(np.float32))
    writer.add_array_attachment("influence_functions.npy", IF.astype(np.float32))
    writer.add_array_attachment("pupil_mask.npy", bench.dm.pupil_mask_)
    writer.add_array_attachment("actuator_mask.npy", bench.dm.actuator_mask_)
    writer.add_array_attachment("subaperture_mask.npy", bench.wfs.subaperture_mask_)
    writer.add_vector_channel("/wfs/slopes", ns, units="nm", frames_expected=sc.frames)
    writer.add_vector_channel("/dm/commands", m, units="nm", frames_expected=sc.frames)
    writer.add_vector_channel("/truth/dm_projection", m, units="nm", frames_expected=sc.frames)
    writer.add_vector_channel("/pol/commands", m, units="nm", frames_expected=sc.frames)
    if sc.truth_phase:
        writer.add_image_channel("/truth/phase", npx, npx, units="nm", frames_expected=sc.frames)
    # The recorded control matrix is float32 on disk: reconstruct POL with exactly that one.
    R32 = bench.control_matrix.astype(np.float32).astype(np.float64)
    D32 = bench.interaction_matrix.astype(np.float32).astype(np.float64)
    if sc.truth_phase:
        from telemetry_tools.control.pol import MirrorSurfaces

        surfaces = MirrorSurfaces(IF, bench.dm.pupil_mask_, outside=0.0)

    prog, own = _progress(progress, sc.frames)
    held: list[BenchBlock] = []
    held_n = 0
    rec = None
    est = None
    pol_frames = 0
    try:
        done = 0
        while done < sc.frames:
            k = min(sc.block, sc.frames - done)
            with np.errstate(over="ignore", invalid="ignore"):
                # an unstable loop overflows: refused just below, with the frame it starts at
                b = bench.step(k)
                done += k
                keep = b.recorded
                fr = b.frames[keep]
                t_ns = np.round(fr * dt_ns).astype(np.int64)
                s32 = b.slopes[keep].astype(np.float32)
                c32 = b.commands[keep].astype(np.float32)
            _refuse_non_finite(sc, fr, s32, c32)
            if fr.size:
                writer.write("/wfs/slopes", fr, t_ns, s32)
                writer.write("/dm/commands", fr, t_ns, c32)
                writer.write("/truth/dm_projection", fr, t_ns, b.truth[keep].astype(np.float32))
                if sc.truth_phase:
                    writer.write("/truth/phase", fr, t_ns, surfaces(b.truth[keep]))
            blk = BenchBlock(fr, s32, c32, None, None)  # type: ignore[arg-type]
            if rec is None:
                held.append(blk)
                held_n += fr.size
                if held_n < estimate_frames and done < sc.frames:
                    prog.update(k)
                    continue
                hf = np.concatenate([h.frames for h in held])
                est = polmod.estimate_latency(np.concatenate([h.slopes for h in held]),
                                              np.concatenate([h.commands for h in held]),
                                              R32, frames=hf,
                                              interaction_matrix=D32)
                rec = polmod.POLReconstructor(R32, est.latency)
                todo, held = held, []
            else:
                todo = [blk]
            for h in todo:
                pf, P = rec.step(h.frames, h.slopes, h.commands)
                if pf.size:
                    writer.write("/pol/commands", pf, np.round(pf * dt_ns).astype(np.int64), P)
                    pol_frames += pf.size
            prog.update(k)
    finally:
        if own:
            prog.close()
    assert est is not None
    meta["pol_latency_frames"] = repr(est.latency)
    writer.add_metadata("telemetry_tools", meta)
    writer.add_metadata("bench", bmeta)
    writer.add_metadata("pol", {
        "latency_frames": repr(est.latency), "method": "commands",
        "latency_source": "estimated (pol.estimate_latency scan)",
        "latency_cost": repr(est.cost), "latency_contrast": repr(est.contrast()),
        "latency_frames_used": str(est.frames_used), "frames": str(pol_frames),
        "true_latency_frames": repr(sc.latency),
    })
    return meta


def _refuse_non_finite(sc: BenchScenario, frames: np.ndarray, slopes: np.ndarray,
                       commands: np.ndarray) -> None:
    """TTError naming the first frame whose slopes or commands (as written, float32) are not
    finite: the loop diverged, and a log of inf/NaN must not be written."""
    bad = ~(np.isfinite(slopes).all(axis=1) & np.isfinite(commands).all(axis=1))
    if bad.any():
        first = int(frames[int(np.argmax(bad))])
        raise TTError(f"the bench loop diverged: slopes or commands are not finite (float32) "
                      f"from frame {first} on (control gain {sc.gain:g}, leak {sc.leak:g}, "
                      f"latency {sc.latency:g} frames is unstable); lower [control] gain "
                      "(0.2 is usual) or raise leak; nothing was written")


def closed_loop_check_for_scenario(scenario: BenchScenario | str | os.PathLike[str], *,
                                   l: int = 60_000, n: int = 5, alpha: float = 1.0,  # noqa: E741
                                   lag: int | None = None, eval_frames: int = 10_000,
                                   mix: float = 1.0, quiet: bool = True) -> ClosedLoopCheck:
    """Run :func:`control.closed_loop.closed_loop_check` on a fresh bench of this scenario."""
    from telemetry_tools.control.closed_loop import closed_loop_check

    sc = scenario if isinstance(scenario, BenchScenario) else load_bench_scenario(scenario)
    bench = Bench(sc)
    return closed_loop_check(bench, bench.metric().rms_nm, l=l, n=n, alpha=alpha, lag=lag,
                             eval_frames=eval_frames, gain=sc.gain, leak=sc.leak, mix=mix,
                             quiet=quiet)


def closed_loop_check_for_log(metadata: dict[str, dict[str, str]], **kwargs: Any
                              ) -> ClosedLoopCheck | None:
    """The closed-loop check for a bench log (its ``telemetry_tools`` metadata), else None.

    ``tt replay`` calls this for closed-loop logs: the loop can only be closed again on an
    emulated bench, rebuilt from the scenario TOML stored in the log.
    """
    top = metadata.get("telemetry_tools", {})
    if top.get("source") != "bench" or not top.get("scenario_toml"):
        return None
    return closed_loop_check_for_scenario(load_bench_scenario(top["scenario_toml"]), **kwargs)


__all__ = [
    "Bench", "BenchBlock", "BenchScenario", "DeformableMirror", "ShackHartmann",
    "closed_loop_check_for_log", "closed_loop_check_for_scenario", "default_bench_path",
    "ingest_bench", "load_bench_scenario", "poke_interaction_matrix",
    "scenario_metadata", "split_latency", "tikhonov_control_matrix",
]
