"""Screenshot a rerun recording in the real viewer, headless, to look at what users will see.

    python examples/rrd_screenshot.py replay.rrd -o replay.png [--size 1800x1200]

Needs a Vulkan driver: on Debian/Ubuntu ``apt-get install -y mesa-vulkan-drivers`` (the software
rasteriser lavapipe is enough). Runs ``rerun --headless --screenshot-to`` with analytics off, the
viewer's server bound to 127.0.0.1 on a free port, and a time limit; checks that a PNG came out.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path


def _viewer() -> str:
    """The rerun viewer binary (rerun-sdk ships it inside the rerun_cli package)."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun")
        if exe.exists():
            return str(exe)
    except ImportError:
        pass
    return shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))


def screenshot(rrd: str | Path, out: str | Path, size: str = "1800x1200",
               timeout: float = 180.0) -> Path:
    """Render ``rrd`` in the headless viewer into the PNG ``out``; raise RuntimeError if not."""
    exe = _viewer()
    out = Path(out)
    env = dict(os.environ, RERUN_ANALYTICS="off")
    with tempfile.TemporaryDirectory() as tmp:
        tmp_png = Path(tmp) / "shot.png"
        cmd = [exe, "--headless", "--screenshot-to", str(tmp_png), "--window-size", size,
               "--bind", "127.0.0.1", "--port", "auto", str(rrd)]
        log = Path(tmp) / "viewer.log"
        # The viewer's output goes to a file, not a pipe, and the binary runs directly (not the
        # Python launcher), so a time-out ends the viewer itself.
        with open(log, "w") as fh:
            proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env)
            try:
                code = proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                code = proc.wait()
        if not tmp_png.exists() or tmp_png.read_bytes()[:8] != b"\x89PNG\r\n\x1a\n":
            raise RuntimeError(f"no screenshot from {' '.join(cmd)} (exit {code}): "
                               f"{log.read_text(errors='replace').strip()[-400:]}")
        shutil.move(str(tmp_png), out)
    return out


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def screenshot_api(rrd: str | Path, out: str | Path, size: str = "1800x1200",
                   timeout: float = 180.0) -> Path:
    """The same through ``rerun.Viewer`` (rerun-sdk with the viewer-control API): open the
    recording, wait until the viewer reports nothing left loading, then take the screenshot.

    ``--screenshot-to`` shoots as soon as the first frame is painted, which on a software
    rasteriser can be before a large recording (or its blueprint) has arrived.
    """
    import time

    import rerun as rr

    os.environ["RERUN_ANALYTICS"] = "off"
    out = Path(out).resolve()
    viewer = rr.Viewer.spawn(headless=True, port=_free_port(), executable_path=_viewer(),
                             hide_welcome_screen=True,
                             extra_args=["--bind", "127.0.0.1", "--window-size", size])
    try:
        viewer.open(str(Path(rrd).resolve()))
        t0 = time.monotonic()
        while True:
            state = viewer.get_state()
            if not state.loading and state.recordings:
                break
            if time.monotonic() - t0 > timeout:
                raise RuntimeError(f"the viewer was still loading {rrd} after {timeout:g} s")
            time.sleep(0.5)
        time.sleep(2.0)  # let the views lay out and paint once everything is there
        viewer.save_screenshot(str(out))
    finally:
        viewer.quit()
    if not out.exists():
        raise RuntimeError(f"the viewer saved no screenshot to {out}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rrd")
    ap.add_argument("-o", "--output", default=None, help="PNG (default: RRD with .png)")
    ap.add_argument("--size", default="1800x1200", help="window size in logical points")
    args = ap.parse_args()
    out = args.output or str(Path(args.rrd).with_suffix(".png"))
    import rerun as rr

    shoot = screenshot_api if hasattr(rr, "Viewer") and hasattr(rr.Viewer, "spawn") \
        else screenshot
    print(shoot(args.rrd, out, args.size))


if __name__ == "__main__":
    main()
