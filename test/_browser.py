"""Helpers of the real-browser test: a loopback static server with HTTP range requests,
headless Chromium screenshots, and the pixel check of the cmm_ros layout.

The web app is the prebuilt Foxglove Studio bundle of ``@foxglove/studio-base`` 1.48
(MPL-2.0, npm) booted by ``test/browser/index.html``; MCAP files are opened through its
``remote-file`` data source, which reads them with range requests.
"""

from __future__ import annotations

import http.server
import os
import shutil
import subprocess
import threading
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

import numpy as np

WEB = Path(__file__).resolve().parent / 'browser'
BUNDLE = WEB / 'node_modules' / '@foxglove' / 'studio-base' / 'assets' / 'index.js'

#: Marker colours (cmm_ros.nodes.viz_node.COLOURS) as 0..255 RGB, with the part drawn in it.
PARTS: dict[str, tuple[int, int, int]] = {
    'legs': (255, 140, 0),
    'platform': (26, 89, 255),
    'ellipsoid': (230, 0, 230),
}


def chromium() -> str | None:
    """Path of the Chromium executable (Debian package ``chromium``), or None."""
    for name in ('chromium', 'chromium-browser', 'google-chrome'):
        path = shutil.which(name)
        if path:
            return path
    return None


class _Handler(http.server.SimpleHTTPRequestHandler):
    """Static files from ``directory`` plus ``routes`` (URL path -> file), with Range."""

    routes: Mapping[str, Path] = {}

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002
        pass

    def translate_path(self, path: str) -> str:
        clean = path.split('?', 1)[0].split('#', 1)[0]
        if clean in self.routes:
            return str(self.routes[clean])
        return super().translate_path(path)

    def send_head(self):  # type: ignore[no-untyped-def]
        rng = self.headers.get('Range')
        path = Path(self.translate_path(self.path))
        if not rng or not path.is_file():
            return super().send_head()
        size = path.stat().st_size
        try:
            unit, spec = rng.split('=', 1)
            first, last = spec.split(',')[0].split('-')
            start = int(first) if first else max(0, size - int(last))
            end = min(int(last), size - 1) if (first and last) else size - 1
        except ValueError:
            self.send_error(416)
            return None
        if unit.strip() != 'bytes' or start > end or start >= size:
            self.send_error(416)
            return None
        f = open(path, 'rb')  # noqa: SIM115 (closed by copyfile's caller)
        f.seek(start)
        self._range_left = end - start + 1
        self.send_response(206)
        self.send_header('Content-Type', self.guess_type(str(path)))
        self.send_header('Content-Range', f'bytes {start}-{end}/{size}')
        self.send_header('Content-Length', str(self._range_left))
        self.send_header('Accept-Ranges', 'bytes')
        self.end_headers()
        return f

    def copyfile(self, source, outputfile):  # type: ignore[no-untyped-def]
        left = getattr(self, '_range_left', None)
        if left is None:
            return super().copyfile(source, outputfile)
        self._range_left = None
        while left > 0:
            buf = source.read(min(left, 1 << 16))
            if not buf:
                break
            outputfile.write(buf)
            left -= len(buf)

    def end_headers(self) -> None:
        self.send_header('Access-Control-Allow-Origin', '*')
        self.send_header('Accept-Ranges', 'bytes')
        super().end_headers()


@contextmanager
def serve(routes: Mapping[str, Path]) -> Iterator[str]:
    """Serve ``test/browser`` and ``routes`` on 127.0.0.1 (free port); yields the base URL."""
    handler = type('Handler', (_Handler,), {'routes': dict(routes)})

    def make(*args, **kwargs):  # type: ignore[no-untyped-def]
        return handler(*args, directory=str(WEB), **kwargs)
    server = http.server.ThreadingHTTPServer(('127.0.0.1', 0), make)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f'http://127.0.0.1:{server.server_address[1]}'
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5)


def screenshot(url: str, out: Path, *, budget_ms: int = 25000, size: str = '1600,1000',
               timeout: float = 150.0) -> subprocess.CompletedProcess[str]:
    """Headless Chromium screenshot of ``url`` after ``budget_ms`` of virtual time."""
    exe = chromium()
    if exe is None:
        raise RuntimeError('chromium not found (Debian package chromium)')
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists():
        out.unlink()
    profile = out.parent / f'.{out.stem}-profile'
    shutil.rmtree(profile, ignore_errors=True)
    cmd = [exe, '--headless=new', '--no-sandbox', '--disable-dev-shm-usage',
           '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist',
           '--no-first-run', '--no-default-browser-check', '--disable-extensions',
           f'--user-data-dir={profile}', f'--window-size={size}', '--hide-scrollbars',
           f'--virtual-time-budget={budget_ms}', f'--screenshot={out}', url]
    env = dict(os.environ)
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    finally:
        shutil.rmtree(profile, ignore_errors=True)


def colour_pixels(png: Path, region: tuple[float, float, float, float] = (0, 0, 1, 1),
                  tol: int = 40) -> dict[str, int]:
    """Pixels near each part's colour inside ``region`` (fractions x0, y0, x1, y1)."""
    import matplotlib.image as mpimg
    img = mpimg.imread(str(png))
    rgb = (np.asarray(img)[..., :3] * (255 if img.dtype != np.uint8 else 1)).astype(int)
    h, w = rgb.shape[:2]
    x0, y0, x1, y1 = region
    sub = rgb[int(y0 * h):int(y1 * h), int(x0 * w):int(x1 * w)]
    out = {}
    for name, colour in PARTS.items():
        d = np.abs(sub - np.asarray(colour)).max(axis=2)
        out[name] = int((d <= tol).sum())
    return out
