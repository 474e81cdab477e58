"""The closed-loop AO bench emulator (SEAL-like) as an explicit stepping object."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from telemetry_tools.control.loop import ClosedLoop, Controller, IntegratorController
from telemetry_tools.errors import TTError
from telemetry_tools.optics.dm import DeformableMirror
from telemetry_tools.optics.screens import generator_state, set_generator_state
from telemetry_tools.optics.turbulence import WAVELENGTH_NM
from telemetry_tools.optics.wfs import (
    ShackHartmann,
    poke_interaction_matrix,
    tikhonov_control_matrix,
)
from telemetry_tools.scenarios.bench import BenchScenario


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
        from telemetry_tools.optics.atmosphere import FrozenFlow
        from telemetry_tools.optics.pupil import mode_basis

        if not isinstance(scenario, BenchScenario):  # (a BenchScenario is valid when built)
            raise TTError(f"Bench takes a BenchScenario, got {type(scenario).__name__}")
        self.scenario = sc = scenario
        self.dm = DeformableMirror(sc.actuators, sc.coupling, sc.n_pix, sc.diameter)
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
                                diameter=sc.diameter, n_pix=sc.actuators, rate=sc.rate,
                                seed=turb_seed, motion="box")
        # box motion, as the frozen-flow scenarios: bilinear screens sampled at the actuators are
        # piecewise linear in time between crossings, which flatters any linear predictor (EOF
        # on the POL streams) and is not a property of the atmosphere.
        self._noise_rng = np.random.default_rng(noise_seed)
        self._drop_rng = np.random.default_rng(drop_seed)
        self._ptt = mode_basis(self.dm.actuator_mask_) if sc.remove_ptt else None
        self._act_idx = np.flatnonzero(self.dm.actuator_mask_.ravel())
        # rad at 500 nm -> nm of OPD, then into the DM's linear range.
        self._scale = WAVELENGTH_NM / (2.0 * math.pi) * sc.opd_scale
        self.frame = 0
        self._scr: np.ndarray | None = None

    # -- LoopPlant protocol (used by experiments.closed_loop.closed_loop_check)

    def disturbance(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Next ``k`` frames of turbulence ``x (k, m)`` (nm on the DM) and slope noise (k, n_s)."""
        # The phase is rendered a few hundred frames at a time (the flow's own sub-block) into
        # one small reused buffer and its actuator columns taken from there: no (k, n, n) array,
        # and the same frames as one call (the flow gives the same bytes for any blocking).
        # `take` copies the columns straight into a C-contiguous array (a fancy column index
        # gave a non-C-contiguous one, which made every later product 10x slower, and its copy
        # took 8x longer than `take`); the values are the same bytes either way.
        x = np.empty((k, self._act_idx.size))
        step = self._flow.block_frames
        for a in range(0, k, step):
            kk = min(step, k - a)
            phase = self._scratch(kk)
            self._flow.step(kk, out=phase)
            np.take(phase.reshape(kk, -1), self._act_idx, axis=1, out=x[a:a + kk], mode="clip")
        if self._ptt is not None:
            x -= (x @ self._ptt) @ self._ptt.T
        x *= self._scale
        noise = self._noise_rng.standard_normal((k, self.n_slopes))
        noise *= self.scenario.noise_nm
        self.frame += k
        return x, noise

    def _scratch(self, k: int) -> np.ndarray:
        # Phase frames of one sub-block, reused from block to block (~2 MB for the default
        # bench, where the whole block's frames were 19 MB of fresh memory every block).
        n = self._flow.n_pix
        if self._scr is None or self._scr.shape[0] < k:
            self._scr = np.empty((self._flow.block_frames, n, n))
        return self._scr[:k]

    def copy(self) -> Bench:
        """An independent bench with the same state (same future turbulence and noise)."""
        new = copy.copy(self)
        new._flow = copy.deepcopy(self._flow)
        new._noise_rng = copy.deepcopy(self._noise_rng)
        new._drop_rng = copy.deepcopy(self._drop_rng)
        new.loop = self.loop.copy()
        new.controller = copy.deepcopy(self.controller)
        new._scr = None                           # its own scratch (it may step in a thread)
        return new

    # -- checkpoints

    def state(self) -> dict[str, np.ndarray]:
        """The bench's exact state as plain arrays (no pickle): the frame, the turbulence
        (``flow.*``: live screen rows, their generators), the noise and drop generators, the
        commands in flight and the controller's last command. :meth:`from_state` continues it
        with the same bytes."""
        ctl = self.controller
        if not isinstance(ctl, IntegratorController):
            raise TTError(f"a bench checkpoint holds the integrator's state, not a "
                          f"{type(ctl).__name__}'s")
        c = getattr(ctl, "c_", None)
        out = {f"flow.{k}": v for k, v in self._flow.state().items()}
        out.update({
            "frame": np.array(self.frame, dtype=np.int64),
            "noise_rng": generator_state(self._noise_rng),
            "drop_rng": generator_state(self._drop_rng),
            "loop_hist": self.loop.hist_.copy(),
            # empty: the controller has not run yet (it is reset when it first does)
            "controller_c": np.zeros(0) if c is None else np.array(c, dtype=np.float64),
        })
        return out

    @classmethod
    def from_state(cls, scenario: BenchScenario, state: dict[str, np.ndarray]) -> Bench:
        """A bench of ``scenario`` continuing from :meth:`state` (of a bench of that scenario)."""
        bench = cls(scenario)
        bench.set_state(state)
        return bench

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        """Continue from :meth:`state`; TTError when it does not fit this scenario's bench (the
        bench may then be part restored: restore into a :meth:`copy`)."""
        keys = {"frame", "noise_rng", "drop_rng", "loop_hist", "controller_c"}
        missing = keys - set(state)
        if missing:
            raise TTError(f"bench checkpoint lacks {', '.join(sorted(missing))}")
        hist = np.asarray(state["loop_hist"])
        c = np.asarray(state["controller_c"])
        frame = np.asarray(state["frame"])
        if (hist.shape != self.loop.hist_.shape or hist.dtype != np.float64
                or c.dtype != np.float64 or c.shape not in ((0,), (self.m,))
                or frame.shape != () or frame.dtype.kind not in "iu" or int(frame) < 0):
            raise TTError(f"bench checkpoint does not fit this bench: commands in flight "
                          f"{hist.shape} (expected {self.loop.hist_.shape}), controller "
                          f"{c.shape}, frame {frame!r}")
        flow = {k[5:]: v for k, v in state.items() if k.startswith("flow.")}
        if int(np.asarray(flow.get("frame", -1))) != int(frame):
            raise TTError("bench checkpoint: the turbulence and the loop are at different frames")
        self._flow.set_state(flow)
        set_generator_state(self._noise_rng, state["noise_rng"])
        set_generator_state(self._drop_rng, state["drop_rng"])
        self.loop.reset()
        self.loop.hist_ = hist.copy()
        if c.size:
            self.controller.prime(c)
            self.controller._tt_ready = True      # primed: the loop must not reset it
        else:
            self.controller = IntegratorController(self.scenario.gain, self.scenario.leak)
        self.frame = int(frame)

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
        from telemetry_tools.optics.dm import DMMetric

        return DMMetric(self.influence_functions(), self.dm.pupil_mask_)


def scenario_metadata(sc: BenchScenario, bench: Bench | None = None) -> dict[str, str]:
    """The ``bench`` metadata record: the bench's physical and loop parameters (strings)."""
    b = bench or Bench(sc)
    return {
        "actuators_across": str(sc.actuators), "n_actuators": str(b.m),
        "coupling": repr(sc.coupling), "pupil_pixels": str(sc.n_pix),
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

