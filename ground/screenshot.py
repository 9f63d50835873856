"""Screenshot of a recording in Rerun's viewer, headless: ``python -m ground.screenshot``.

    python -m ground.screenshot pass.rrd docs/ground_view.png --time 350

Spawns a headless viewer (rerun-sdk 0.41's experimental ``ViewerClient``; it needs a Vulkan
adapter, e.g. Mesa's software rasterizer from ``apt-get install mesa-vulkan-drivers``) on a
loopback port, opens the recording, waits until it has finished loading, puts the time cursor at
``--time`` seconds of onboard time (paused) and saves the whole window. ``rerun FILE.rrd
--headless --screenshot-to out.png`` is simpler but shoots before a large recording has loaded.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def screenshot(rrd: str | Path, png: str | Path, *, t_s: float | None = None, port: int = 9891,
               settle_s: float = 3.0, timeout_s: float = 60.0) -> Path:
    """Save a PNG of ``rrd`` in the default blueprint; returns the PNG's path."""
    from rerun.experimental import ViewerClient

    from ground.view import ONBOARD

    png = Path(png).resolve()
    png.parent.mkdir(parents=True, exist_ok=True)
    viewer = ViewerClient.spawn(headless=True, port=port, hide_welcome_screen=True)
    try:
        viewer.open(str(Path(rrd).resolve()))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = viewer.get_state()
            if not st.loading and st.recordings and any(r.timelines for r in st.recordings):
                break
            time.sleep(0.5)
        else:
            raise TimeoutError(f"viewer did not finish loading {rrd} in {timeout_s} s")
        if t_s is not None:
            viewer.set_time(ONBOARD, duration=t_s, play_state="paused")
        time.sleep(settle_s)           # let the views lay out and the notifications fade
        viewer.save_screenshot(str(png))
    finally:
        viewer.quit()
    return png


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ground.screenshot", description=__doc__.split("\n\n")[0])
    ap.add_argument("rrd")
    ap.add_argument("png")
    ap.add_argument("--time", type=float, help="onboard time (s) to show; default: as loaded")
    ap.add_argument("--port", type=int, default=9891, help="viewer port on 127.0.0.1")
    args = ap.parse_args(argv)
    print(screenshot(args.rrd, args.png, t_s=args.time, port=args.port))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
