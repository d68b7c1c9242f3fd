"""Screenshots of an X display (Pillow's ImageGrab) until the rerun web viewer shows a recording, for
`make check-viewer`.

A page counts as showing the recording when enough of it is drawn (pixels away from the page's dominant
background colour) and enough of that is in colour (the reward series, the 3D paths): a blank page has neither, and
rerun's welcome page (no recording) is grey text on the background. The recording streams in over a minute or
more on a software rasterizer (the episode table last), so the page must also have settled: two screenshots in a
row differing in under `--settled` of their pixels. Polls every few seconds up to a limit; saves the last
screenshot; exits 1 when the page never qualifies.

    python scripts/check_viewer.py --display :99 --out shot.png [--timeout 240] [--min-drawn 0.15] [--min-colour 0.01]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image, ImageGrab


def measure(img: Image.Image) -> dict[str, float]:
    """Share of drawn pixels (off the dominant colour by more than 24 levels in some channel) and of coloured ones
    (channel spread above 60 levels)."""
    rgb = np.asarray(img.convert("RGB")).astype(np.int16)
    flat = rgb.reshape(-1, 3)
    values, counts = np.unique(flat // 8, axis=0, return_counts=True)
    background = values[np.argmax(counts)] * 8 + 4
    drawn = np.abs(flat - background).max(1) > 24
    colour = (flat.max(1) - flat.min(1)) > 60
    return {"drawn": float(drawn.mean()), "colour": float(colour.mean()), "background": background.tolist()}


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--display", required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--timeout", type=float, default=240.0)
    p.add_argument("--every", type=float, default=10.0)
    p.add_argument("--min-drawn", type=float, default=0.15)
    p.add_argument("--min-colour", type=float, default=0.01)
    p.add_argument("--settled", type=float, default=0.01)
    a = p.parse_args()
    start = time.monotonic()
    last = None
    while True:
        img = ImageGrab.grab(xdisplay=a.display)
        m = measure(img)
        pixels = np.asarray(img.convert("RGB")).astype(np.int16)
        changed = 1.0 if last is None else float((np.abs(pixels - last).max(2) > 24).mean())
        last = pixels
        waited = time.monotonic() - start
        print(f"{waited:5.0f} s: {100 * m['drawn']:.1f}% drawn, {100 * m['colour']:.2f}% in colour "
              f"(background {m['background']}), {100 * changed:.1f}% changed", flush=True)
        ok = m["drawn"] >= a.min_drawn and m["colour"] >= a.min_colour and changed < a.settled
        if ok or waited >= a.timeout:
            img.save(a.out)
            print(f"{'OK' if ok else 'FAILED'}: screenshot {a.out} (needs >= {100 * a.min_drawn:g}% drawn, >= "
                  f"{100 * a.min_colour:g}% in colour, settled)")
            return int(not ok)
        time.sleep(a.every)


if __name__ == "__main__":
    sys.exit(main())
