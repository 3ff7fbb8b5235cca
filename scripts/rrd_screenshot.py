"""Open a Rerun recording in Rerun's web viewer in headless Chromium and save screenshots (docs/recording.md).

    python scripts/rrd_screenshot.py r.rrd --at start --at end -o docs/img/reach-left-{at}.png

Serves the file with the venv's ``rerun --serve-web`` on loopback ports, opens the viewer page in
Debian's Chromium (``/usr/bin/chromium``, driven by Playwright; no browser is downloaded) with
software WebGL (SwiftShader), waits until the whole ``step`` range has arrived, pauses playback, puts
the time cursor at each ``--at`` and saves the page as a PNG (quantised to 256 colours with Pillow:
~100-200 KB at the default 1280x720).

``--at``: ``start`` / ``end`` (of episode ``--episode``, from the recording's ``episode`` series), or
a step number. The viewer's timeline is left as the viewer chose it (the script prints which one;
``--timeline`` switches first, for recordings made before issue 42). The web viewer page's
``WebHandle`` (its JS API: ``set_time_for_timeline``, ``set_playing``, ...) is made reachable by
rewriting one line of the served page in the browser (``window.__rerun_handle``); every request
that is not to 127.0.0.1 is refused.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from collections.abc import Iterator
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    # WebGL without a GPU: ANGLE on SwiftShader (CPU)
    "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
    # the page (127.0.0.1:W) reads the recording from rerun's gRPC proxy (127.0.0.1:G): Chromium's Local
    # Network Access checks would ask for a permission nobody can give headless
    "--disable-features=LocalNetworkAccessChecks,PrivateNetworkAccessSendPreflights",
]
HANDLE_LINE = "let handle = new wasm_bindgen.WebHandle(options);"
"""The served index.html's line creating the viewer; rewritten to also set ``window.__rerun_handle``."""


class ScreenshotError(Exception):
    """A one-line reason the screenshot could not be made."""


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def recording_facts(path: Path) -> tuple[str, dict[int, tuple[int, int]], tuple[int, int]]:
    """(recording id, {episode: (first step, last step)}, (first step, last step) of the whole recording)."""
    import numpy as np
    import rerun.dataframe as rdf

    rec = rdf.load_recording(str(path))
    timelines = {c.name for c in rec.schema().index_columns()}
    if "step" not in timelines:
        raise ScreenshotError(f"{path} has no 'step' timeline (timelines: {sorted(timelines)})")
    table = rec.view(index="step", contents="/reward/total").select().read_all()
    steps = np.asarray(table.column("step").to_pylist(), np.int64)
    if steps.size == 0:
        raise ScreenshotError(f"{path} has no /reward/total rows on 'step'")
    episodes: dict[int, tuple[int, int]] = {}
    if "/episode" in {c.entity_path for c in rec.schema().component_columns()}:
        ep = rec.view(index="step", contents="/episode").select().read_all()
        idx = np.asarray([r[0] for r in ep.column("/episode:Scalar").to_pylist()], np.int64)
        at = np.asarray(ep.column("step").to_pylist(), np.int64)
        for e in np.unique(idx):
            episodes[int(e)] = (int(at[idx == e].min()), int(at[idx == e].max()))
    else:  # a recording made before the episode series: one span
        episodes[0] = (int(steps.min()), int(steps.max()))
    return rec.recording_id(), episodes, (int(steps.min()), int(steps.max()))


@contextlib.contextmanager
def served(path: Path, rerun_exe: str, timeout_s: float) -> Iterator[str]:
    """``rerun --serve-web`` on loopback ports for ``path``; yields the viewer page's URL."""
    grpc, web = free_port(), free_port()
    cmd = [rerun_exe, "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc), "--web-viewer-port", str(web),
           "--threads", "1", str(path)]
    # its own process group: the venv's ``rerun`` is a Python launcher whose child is the viewer binary
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            if proc.poll() is not None:
                err = (proc.stderr.read() if proc.stderr else "").strip().splitlines()
                raise ScreenshotError(f"rerun --serve-web exited ({err[-1] if err else proc.returncode})")
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise ScreenshotError(f"rerun's web viewer did not answer on 127.0.0.1:{web}") from None
                time.sleep(0.3)
        source = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
        yield f"http://127.0.0.1:{web}/?url={source}&renderer=webgl&hide_welcome_screen&persist=0"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)


def quantised_png(raw: bytes, out: Path) -> int:
    """Save a PNG screenshot as a 256-colour optimised PNG; returns the file size in bytes."""
    import io

    from PIL import Image

    img = Image.open(io.BytesIO(raw)).convert("RGB")
    img.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(out, optimize=True)
    return out.stat().st_size


def cursor_steps(at: list[str], episode: int, episodes: dict[int, tuple[int, int]]) -> list[tuple[str, int]]:
    """Each ``--at`` as (label, step): start / end of the episode, or a step number."""
    if episode not in episodes:
        raise ScreenshotError(f"--episode {episode}: the recording has episodes {sorted(episodes)}")
    first, last = episodes[episode]
    out = []
    for a in at:
        if a == "start":
            out.append((a, first))
        elif a == "end":
            out.append((a, last))
        elif a.lstrip("-").isdigit():
            out.append((a, int(a)))
        else:
            raise ScreenshotError(f"--at must be start, end or a step number (got {a!r})")
    return out


def screenshots(path: Path, pattern: str, at: list[str], episode: int = 0, size: tuple[int, int] = (1280, 720),
                timeline: str | None = None, settle_s: float = 6.0, timeout_s: float = 300.0,
                rerun_exe: str | None = None, chromium: str = CHROMIUM) -> list[tuple[Path, int, str]]:
    """Screenshots of ``path`` at each ``at``: [(png, size in bytes, the viewer's timeline when it opened)]."""
    from playwright.sync_api import Error as PlaywrightError
    from playwright.sync_api import sync_playwright

    if not path.is_file():
        raise ScreenshotError(f"no recording at {path}")
    if not Path(chromium).exists():
        raise ScreenshotError(f"no Chromium at {chromium} (Debian: apt-get install chromium)")
    exe = rerun_exe or shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    rec_id, episodes, (first, last) = recording_facts(path)
    cursors = cursor_steps(at, episode, episodes)
    if len(cursors) > 1 and "{at}" not in pattern:
        raise ScreenshotError("-o needs an {at} placeholder for several --at")
    results = []
    with served(path, exe, 30.0) as url, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium, args=CHROMIUM_FLAGS, headless=True)
        try:
            # small while the recording streams in: every frame is drawn on the CPU (SwiftShader), and the
            # viewer redraws while data arrives; the full size only for the screenshots
            page = browser.new_page(viewport={"width": 320, "height": 180}, device_scale_factor=1)
            page_url = url.split("?")[0]

            def route(r) -> None:
                req = r.request.url
                if not req.startswith("http://127.0.0.1:"):
                    r.abort()  # fonts.googleapis.com and the like: nothing leaves the machine
                elif req.split("?")[0] in (page_url, page_url.rstrip("/")) and r.request.resource_type == "document":
                    resp = r.fetch()
                    body = resp.text()
                    if HANDLE_LINE not in body:
                        raise ScreenshotError("the served viewer page has changed: no WebHandle line to hook")
                    r.fulfill(response=resp, body=body.replace(
                        HANDLE_LINE, HANDLE_LINE + " window.__rerun_handle = handle;"))
                else:
                    r.continue_()

            page.route("**/*", route)
            t0 = time.monotonic()
            page.goto(url, wait_until="load", timeout=timeout_s * 1000)
            deadline = time.monotonic() + timeout_s
            opened_on = None
            while time.monotonic() < deadline:  # wait for the recording, then for its whole step range
                state = page.evaluate(
                    """([id]) => { const h = window.__rerun_handle; if (!h) return null;
                         if (h.has_panicked()) return {panic: h.panic_message()};
                         const t = h.get_active_timeline(id); if (t === undefined) return null;
                         const r = h.get_timeline_time_range(id, "step");
                         return {timeline: t, max: r ? Number(r.max) : null}; }""", [rec_id])
                if state and "panic" in state:
                    raise ScreenshotError(f"the web viewer crashed: {str(state['panic']).splitlines()[0]}")
                if state and state["max"] is not None and state["max"] >= last:
                    opened_on = state["timeline"]  # the viewer's pick once the recording is in
                    break
                time.sleep(0.5)
            else:
                raise ScreenshotError(f"the recording did not load in the web viewer within {timeout_s:.0f} s")
            log(f"loaded in {time.monotonic() - t0:.0f} s; the viewer opened on timeline '{opened_on}'")
            page.evaluate("([id]) => window.__rerun_handle.set_playing(id, false)", [rec_id])
            if timeline is not None:
                page.evaluate("([id, t]) => window.__rerun_handle.set_active_timeline(id, t)", [rec_id, timeline])
            page.set_viewport_size({"width": size[0], "height": size[1]})
            time.sleep(settle_s)  # the 3-D view's camera settles on the scene's bounding box
            for label, step in cursors:
                page.evaluate("([id, t]) => window.__rerun_handle.set_time_for_timeline(id, 'step', t)",
                              [rec_id, step])
                time.sleep(settle_s / 2)
                out = Path(pattern.format(at=label))
                out.parent.mkdir(parents=True, exist_ok=True)
                results.append((out, quantised_png(page.screenshot(timeout=timeout_s * 1000), out), str(opened_on)))
                log(f"{out} (step {step}) after {time.monotonic() - t0:.0f} s")
        except PlaywrightError as e:
            raise ScreenshotError(f"Chromium: {str(e).strip().splitlines()[0]}") from None
        finally:
            browser.close()
    return results


def _exit_on_sigterm(signum: int, frame: object) -> None:
    raise SystemExit(f"error: stopped by signal {signum}")  # unwinds: the server and the browser are closed


def main(argv: list[str] | None = None) -> int:
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", type=Path)
    ap.add_argument("-o", "--out", default="{stem}-{at}.png",
                    help="PNG path; {at} is the --at label, {stem} the recording's name (default {stem}-{at}.png)")
    ap.add_argument("--at", action="append", help="start, end (of --episode) or a step; repeatable (default: end)")
    ap.add_argument("--episode", type=int, default=0)
    ap.add_argument("--size", default="1280x720", help="viewport WIDTHxHEIGHT in pixels")
    ap.add_argument("--timeline", default=None, help="switch the viewer to this timeline first (default: leave it)")
    ap.add_argument("--settle", type=float, default=6.0, help="seconds to let the view settle")
    ap.add_argument("--timeout", type=float, default=300.0,
                    help="seconds to wait for the viewer to load (and for each screenshot)")
    ap.add_argument("--chromium", default=CHROMIUM)
    args = ap.parse_args(argv)
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
        pattern = args.out.replace("{stem}", args.recording.stem)
        done = screenshots(args.recording, pattern, args.at or ["end"], args.episode, (w, h), args.timeline,
                           args.settle, args.timeout, chromium=args.chromium)
    except (ScreenshotError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for out, n, opened_on in done:
        print(f"wrote {out} ({n / 1000:.0f} KB; the viewer opened on timeline '{opened_on}')")
    return 0


if __name__ == "__main__":
    sys.exit(main())
