"""A real browser: headless Chromium and the Foxglove Studio web app (prebuilt bundle of
``@foxglove/studio-base`` 1.48, MPL-2.0, npm) on loopback open a session bag with the
shipped layout (config/foxglove/cmm_layout.json); the screenshot goes to out/, and the
legs, platform and covariance ellipsoid must be drawn in the 3-D panel, which they are
not for a bag without markers.

Needs ``chromium`` (Debian) and ``npm ci`` in test/browser (``.ci/run`` installs both);
skipped with the reason otherwise, except under CI (``CI=true``), where a missing
prerequisite fails the test instead of hiding it.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest
from _browser import BUNDLE, Browser, chromium, colour_pixels, serve
from conftest import REPO

pytestmark = [pytest.mark.slow, pytest.mark.ros]
_MISSING = chromium() is None or not BUNDLE.is_file()
if _MISSING and os.environ.get('CI') != 'true':
    pytestmark.append(pytest.mark.skip(
        reason='needs chromium (apt-get install chromium) and `npm ci` in test/browser'))

LAYOUT = REPO / 'config' / 'foxglove' / 'cmm_layout.json'
#: the 3-D panel's share of the window in the shipped layout (left 58 %, minus the sidebar)
PANEL = (0.27, 0.04, 0.69, 0.9)


def _bag(tmp: Path, viz: bool) -> Path:
    # what users get: the shipped configuration (rectangular tolerances), not the
    # source's eps = 3 sigma, whose ellipsoid is half as wide
    from cmm_ros.core.model.config_file import load_config, read_ros_parameters
    from cmm_ros.session import Target, run_session
    bag = tmp / ('with_markers.mcap' if viz else 'no_markers.mcap')
    plan = [Target('centre', (0.0, 0.0, 0.4), 0.3, 'accepted'),
            Target('outside', (0.3, 0.0, 0.4), 0.3, 'outside_frame'),
            Target('off axis', (0.02, 0.01, 0.38), 0.5, 'accepted')]
    shipped = REPO / 'config' / 'cmm.yaml'
    run_session(plan, load_config(shipped), rate_hz=200.0, record=bag, log=lambda s: None,
                viz=viz, sigma_max=float(read_ros_parameters(shipped)['guard.sigma_max']))
    return bag


def _rfc3339(ns: int) -> str:
    import datetime
    sec, nsec = divmod(int(ns), 1_000_000_000)
    day = datetime.datetime.fromtimestamp(sec, datetime.UTC)
    return day.strftime('%Y-%m-%dT%H:%M:%S') + f'.{nsec:09d}Z'


def _render(bag: Path, png: Path, want_all: bool, wait: float = 240.0) -> dict[str, int]:
    assert not _MISSING, ('CI: chromium or test/browser/node_modules missing '
                          '(.ci/run installs them)')
    browser = Browser()
    try:
        from cmm_ros.bag.reader import bag_info
        seek = _rfc3339(bag_info(bag).end_ns - 100_000_000)  # near the end: every panel has data
        with serve({'/layout.json': LAYOUT, '/bag.mcap': bag}) as url:
            browser.goto(f'{url}/index.html?ds=remote-file&ds.url={url}/bag.mcap&layoutId=cmm'
                         f'&time={seek}')
            deadline = time.monotonic() + wait
            loaded_at = None
            counts: dict[str, int] = {}
            while time.monotonic() < deadline:
                time.sleep(1.0)
                title = str(browser.evaluate('document.title'))
                assert 'boot failed' not in title, title
                if loaded_at is None and browser.evaluate(
                        'document.body.innerText.includes("/joint_states")'):
                    loaded_at = time.monotonic()  # the bag is open (topic list shown)
                browser.screenshot(png)
                counts = colour_pixels(png, PANEL)
                # loaded first: the screenshot is taken after the text check, so the
                # panels can already be drawn while loaded_at is still unset (one CI run)
                if want_all and loaded_at is not None and all(v >= 200 for v in counts.values()):
                    break
                if not want_all and loaded_at is not None and time.monotonic() > loaded_at + 8:
                    break
            assert loaded_at is not None, f'the web app never opened {bag.name}'
            return counts
    finally:
        browser.close()


def test_layout_draws_machine_and_ellipsoid(tmp_path: Path) -> None:
    out = REPO / 'out'
    counts = _render(_bag(tmp_path, True), out / 'foxglove_layout.png', want_all=True)
    assert all(v >= 200 for v in counts.values()), \
        f'parts not drawn (pixels per colour {counts}); see out/foxglove_layout.png'


def test_bag_without_markers_draws_nothing(tmp_path: Path) -> None:
    out = REPO / 'out'
    counts = _render(_bag(tmp_path, False), out / 'foxglove_no_markers.png', want_all=False)
    assert all(v < 200 for v in counts.values()), counts
