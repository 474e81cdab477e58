"""Terminal text: the replay table and the closed-loop check."""

from __future__ import annotations

from telemetry_tools.experiments.closed_loop import ClosedLoopCheck
from telemetry_tools.playback.engine import ReplayResult, _ratio


def format_check(check: ClosedLoopCheck) -> str:
    """The closed-loop check as a small table for the terminal (medians, nm)."""
    c = check
    t0 = c.extra.get("first_compared_frame")
    where = f"frames {t0}–{t0 + c.eval_frames}" if t0 is not None else f"{c.eval_frames} frames"
    # Say what this run did: the filter and the latency may be the replay's, and the emulator
    # may have started from the log's checkpoint rather than frame 0.
    filt = c.extra.get("filter", "trained by the check")
    lat = c.extra.get("latency_source", "estimated")
    emu = c.extra.get("emulator", "run from frame 0")
    lines = [
        f"closed-loop check: the emulated bench rebuilt from the log's scenario ({emu}); EOF "
        f"(n = {c.n}, l = {c.l}, alpha = {c.alpha:.4g}) {filt}, on the POL of an integrator "
        f"run (latency {c.latency_frames:.3f} frames: {lat}), then run inside the loop; {where}",
        f"{'controller':<24}{'replay nm':>12}{'loop (WFS) nm':>16}{'loop (true) nm':>16}",
        "-" * 68,
        f"{'EOF':<24}{c.eof_replay_nm:>12.2f}{c.eof_closed_loop_nm:>16.2f}"
        f"{c.eof_closed_loop_true_nm:>16.2f}",
        f"{'integrator':<24}{c.integrator_replay_nm:>12.2f}{c.integrator_closed_loop_nm:>16.2f}"
        f"{c.integrator_closed_loop_true_nm:>16.2f}",
        f"{'no prediction (hold)':<24}{c.hold_replay_nm:>12.2f}{'—':>16}{'—':>16}",
        f"{'gain EOF vs integrator':<24}{c.gain_replay:>11.2f}×{c.gain_closed_loop:>15.2f}×"
        f"{c.integrator_closed_loop_true_nm / c.eof_closed_loop_true_nm:>15.2f}×",
        f"the replay predicted {c.eof_replay_nm:.2f} nm for EOF, the loop gave "
        f"{c.eof_closed_loop_nm:.2f} nm at the WFS ({c.eof_closed_loop_true_nm:.2f} nm true "
        "residual, which only an emulator knows)",
    ]
    return "\n".join(lines)


def format_table(res: ReplayResult) -> str:
    """A readable summary table for the terminal."""
    p, sp = res.params, res.split
    tr, ev = res.frame_range(sp.train_frames), res.frame_range(sp.eval_frames)
    info = res.eof_info
    lines = [
        f"replay of {p['log']}  {p['channel']}  (m = {info['m']} points, {p['rate_hz']:g} Hz, "
        f"units {p['units']})",
        f"train: frames {tr[0]}–{tr[1]}  (l = {p['l']} histories, n = {p['n']}, lag = {p['lag']}, "
        + (f"alpha = {p['alpha']} = {info['alpha_abs']:.4g} {p['units']}²"
           if isinstance(p["alpha"], str) else f"alpha = {p['alpha']:.6g} {p['units']}²")
        + f", target {p['target']})",
        f"eval:  frames {ev[0]}–{ev[1]}  ({sp.eval} frames)",
    ]
    if p.get("score") == "truth":
        lines.append(f"scored against the truth ({p.get('truth_channel')}): residual = what was "
                     "there at t + lag − the prediction from the measured history (trained on "
                     "the measurement)")
    elif p.get("score") == "measured":
        lines.append("scored against the measurement (residual = measured frame t + lag − "
                     "prediction)")
    if p.get("space") in ("actuator", "modal"):
        lat = p.get("pol_latency_frames")
        lines.append(f"DM vectors in {p['space']} space, scored in {p['units']} on the pupil "
                     "through the "
                     "influence functions"
                     + (f"; POL latency {lat:.3f} frames (estimated from the slopes and commands)"
                        if lat is not None else ""))
    if p.get("pupil"):
        pu = p["pupil"]
        lines.append(f"pupil: {pu['points']} of {pu['grid_points']} points, {pu['source']}")
    if info.get("eigenvalue_max") is not None:
        acc = info.get("eigenvalue_accuracy") or 0.0
        est = (f" (Krylov estimates within {100 * acc:g} %: the true range is at least this "
               "wide)") if acc else ""
        lines.append(f"D Dᵀ: eigenvalues {info['eigenvalue_min']:.3g} … {info['eigenvalue_max']:.3g}"
                     f" {p['units']}²{est}, effective rank {info['rank']} of m·n = {info['mn']}")
    names = list(res.controllers)
    base = [b for b in ("no_prediction", "integrator") if b in res.controllers]
    u = p["units"]
    cis = all(c.median_ci is not None for c in res.controllers.values())
    lvl = f"{100 * res.bootstrap.get('level', 0.95):g} % CI"
    wl = max([30] + [len(c.label) + 2 for c in res.controllers.values()])
    head = f"{'controller':<{wl}}{'median ' + u:>11}" + (f"{lvl:>18}" if cis else "")
    head += f"{'mean ' + u:>10}{'p90 ' + u:>10}"
    head += "".join(f"{'gain vs ' + ('hold' if b == 'no_prediction' else 'integ.'):>16}"
                    for b in base)
    lines += ["", head, "-" * len(head)]
    for name in names:
        c = res.controllers[name]
        s = c.summary
        row = f"{c.label:<{wl}}{s['median_rms_nm']:>11.2f}"
        if cis:
            row += f"{f'{c.median_ci.low:.2f} – {c.median_ci.high:.2f}':>18}"
        row += f"{s['mean_rms_nm']:>10.2f}{s['p90_rms_nm']:>10.2f}"
        for b in base:
            row += (f"{'—':>16}" if b == name else
                    f"{_ratio(res.controllers[b].summary['median_rms_nm'], s['median_rms_nm']):>15.2f}×")
        lines.append(row)
    if cis:
        b = res.bootstrap
        blocks = ", ".join(f"{k} {v}" for k, v in b["block_frames"].items())
        lines.append(f"CI: circular block bootstrap of each controller's per-frame RMS over "
                     f"the evaluation frames ({b['draws']} resamples, seed {b['seed']}; block "
                     f"length by the Politis–White rule on each series: {blocks} frames)")
    lines.append(f"\n(train {res.timings['train']:.2f} s, total {res.timings['total']:.2f} s)")
    for w in res.warnings:
        lines.append(f"warning: {w}")
    return "\n".join(lines)
