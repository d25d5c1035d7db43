"""A screenshot of the gateway's viewer (``GET /``) on an Oakland cloud, with Debian's headless
Chromium driven by playwright: what the README shows.

``python -m bench.viewer_shot --data DIR --out docs/viewer.png`` trains BEST on Oakland's
training cloud (or takes ``--model``), starts the fleet on loopback (``stacklsh up``) with it,
sends a raw part3 cloud (``--cloud``, ak by default) as a scan, waits for the page to draw its
labels and writes the screenshot (a PNG of at most 256 colours). The browser helpers here
serve the viewer's browser test too.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

#: what headless Chromium needs here: software WebGL (SwiftShader), no sandbox for root
CHROMIUM_ARGS = ("--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-gpu-sandbox")


def chromium_path() -> str | None:
    """Debian's chromium (``apt-get install chromium``), or None when it is not installed."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


def launch_chromium(playwright):
    """Debian's Chromium, headless, through playwright (never a browser of playwright's own)."""
    path = chromium_path()
    if path is None:
        raise RuntimeError("Debian's chromium is not installed: apt-get install chromium")
    return playwright.chromium.launch(executable_path=path, args=list(CHROMIUM_ARGS))


def wait_for_frame(page, sensor: str, seq: int, timeout_s: float = 30.0) -> None:
    """Wait until the page draws the labelled cloud ``seq`` of ``sensor`` (its legend says so)."""
    page.wait_for_function(
        "([sensor, seq]) => document.body.dataset.shownSensor === sensor && document.getElementById('frame-info').textContent.includes(`#${seq}:`)",
        arg=[sensor, seq], timeout=timeout_s * 1000)


def shoot(data_dir, out, *, model: str | None = None, cloud: str = "ak", width: int = 1280, height: int = 720, point_size: int = 2) -> dict:
    """Take the screenshot (module docstring); what it shows: cloud, points, labels' counts."""
    import numpy as np
    from PIL import Image
    from playwright.sync_api import sync_playwright

    from trainer import oakland
    from trainer.train import train_oakland
    from worker.localfleet import running_fleet

    with tempfile.TemporaryDirectory(prefix="stacklsh-shot-") as tmp:
        tmp = Path(tmp)
        if model is None:
            model = str(tmp / "best.slh")
            print(f"training BEST on Oakland's training cloud into {model} ...", flush=True)
            train_oakland(data_dir, model)
        scan = oakland.load_raw_labelled(data_dir, cloud)
        with running_fleet(tmp, "shot", features=None, bits=None, model=model, timeout=120) as fleet, sync_playwright() as pw:
            browser = launch_chromium(pw)
            try:
                page = browser.new_page(viewport={"width": width, "height": height})
                page.goto(f"http://{fleet.client.http}/")
                page.wait_for_function("document.getElementById('status').textContent.startsWith('live')")
                fleet.client.scan(scan.name, 1, scan.points, sensor="oakland")
                got = fleet.client.labels(scan.name, 1, timeout=120)
                if got is None:
                    raise RuntimeError(f"the fleet did not label {scan.name}:\n{fleet.log()}")
                labels = got[0]["labels"]
                wait_for_frame(page, "oakland", 1)
                page.eval_on_selector("#size", "(el, v) => { el.value = v; el.dispatchEvent(new Event('input')); }", point_size)
                page.wait_for_function("document.getElementById('m-version').textContent !== '-'")
                time.sleep(0.5)  # one more model poll, and the draw
                Path(out).parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(out))
            finally:
                browser.close()
    Image.open(out).convert("RGB").quantize(colors=256).save(out, optimize=True)
    return {"cloud": scan.name, "points": len(scan.points), "counts": np.bincount(labels, minlength=5).tolist(), "out": str(out)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.viewer_shot", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", help="the oakland3d folder (default: STACKLSH_DATA, else ../shared/data beside the checkout)")
    parser.add_argument("--out", default="docs/viewer.png")
    parser.add_argument("--model", help="a model to serve (default: BEST trained on Oakland's training cloud)")
    parser.add_argument("--cloud", default="ak", choices=["aj", "ak", "al", "am", "an", "ao", "ap"], help="the raw part3 cloud to show")
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--height", type=int, default=720)
    args = parser.parse_args(argv)
    from trainer.oakland import resolve_data_dir

    doc = shoot(resolve_data_dir(args.data), args.out, model=args.model, cloud=args.cloud, width=args.width, height=args.height)
    print(f"{doc['out']}: {doc['cloud']}, {doc['points']:,} points, labelled {doc['counts']} (vegetation, wire, pole, ground, facade)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
