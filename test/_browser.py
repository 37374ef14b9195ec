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
                  tol: int = 50) -> dict[str, int]:
    """Pixels near each part's colour inside ``region`` (fractions x0, y0, x1, y1)."""
    import matplotlib.image as mpimg
    img = mpimg.imread(str(png))
    rgb = (np.asarray(img)[..., :3] * (255 if img.dtype != np.uint8 else 1)).astype(int)
    h, w = rgb.shape[:2]
    x0, y0, x1, y1 = region
    sub = rgb[int(y0 * h):int(y1 * h), int(x0 * w):int(x1 * w)]
    out = {}
    peak = sub.max(axis=2, keepdims=True)
    norm = sub / np.maximum(peak, 1)  # shading changes brightness, not the hue
    for name, colour in PARTS.items():
        c = np.asarray(colour, dtype=float)
        d = np.abs(norm - c / c.max()).max(axis=2)
        out[name] = int(((d <= tol / 255.0) & (peak[..., 0] >= 90)).sum())
    return out


class Browser:
    """Headless Chromium driven over ``--remote-debugging-pipe`` (CDP, fds 3/4; no websocket)."""

    def __init__(self, size: tuple[int, int] = (1600, 1000)):
        import json
        self._json = json
        exe = chromium()
        if exe is None:
            raise RuntimeError('chromium not found (Debian package chromium)')
        import tempfile
        self._profile = tempfile.mkdtemp(prefix='cmm-chromium-')
        cmd_r, self._cmd_w = os.pipe()
        self._out_r, out_w = os.pipe()

        def child() -> None:
            os.dup2(cmd_r, 3)
            os.dup2(out_w, 4)
        self.proc = subprocess.Popen(
            [exe, '--headless=new', '--no-sandbox', '--disable-dev-shm-usage',
             '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist',
             '--no-first-run', '--no-default-browser-check', '--disable-extensions',
             f'--user-data-dir={self._profile}', f'--window-size={size[0]},{size[1]}',
             '--hide-scrollbars', '--remote-debugging-pipe', 'about:blank'],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            preexec_fn=child, pass_fds=tuple(sorted({3, 4, cmd_r, out_w})))
        os.close(cmd_r)
        os.close(out_w)
        self._buf = b''
        self._id = 0
        self.session: str | None = None
        targets = self.call('Target.getTargets')['targetInfos']
        page = next(t for t in targets if t['type'] == 'page')
        self.session = self.call('Target.attachToTarget', targetId=page['targetId'],
                                 flatten=True)['sessionId']

    def call(self, method: str, timeout: float = 60.0, **params: object) -> dict:
        import select
        import time
        self._id += 1
        msg: dict[str, object] = {'id': self._id, 'method': method, 'params': params}
        if self.session is not None and not method.startswith('Target.'):
            msg['sessionId'] = self.session
        os.write(self._cmd_w, self._json.dumps(msg).encode() + b'\0')
        deadline = time.monotonic() + timeout
        while True:
            while b'\0' in self._buf:
                raw, self._buf = self._buf.split(b'\0', 1)
                reply = self._json.loads(raw)
                if reply.get('id') == self._id:
                    if 'error' in reply:
                        raise RuntimeError(f'{method}: {reply["error"]}')
                    return dict(reply.get('result', {}))
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f'no answer to {method} within {timeout} s')
            ready, _, _ = select.select([self._out_r], [], [], left)
            if ready:
                chunk = os.read(self._out_r, 1 << 20)
                if not chunk:
                    raise RuntimeError('chromium exited')
                self._buf += chunk

    def goto(self, url: str) -> None:
        self.call('Page.enable')
        self.call('Page.navigate', url=url)

    def evaluate(self, expr: str) -> object:
        res = self.call('Runtime.evaluate', expression=expr, returnByValue=True)
        return res.get('result', {}).get('value')

    def screenshot(self, path: Path) -> Path:
        import base64
        data = self.call('Page.captureScreenshot', format='png')['data']
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self) -> None:
        try:
            os.close(self._cmd_w)
            os.close(self._out_r)
        except OSError:
            pass
        try:
            self.proc.terminate()
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        shutil.rmtree(self._profile, ignore_errors=True)
