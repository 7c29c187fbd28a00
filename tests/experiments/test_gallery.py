"""The cluster gallery page (caps_rl.experiments.gallery), rendered in a real headless Chromium."""

from __future__ import annotations

import os
import re
import shutil
import subprocess

import numpy as np
import pytest
import torch

from caps_rl.experiments.gallery import ClusterCard, Example, gallery_html, png_bytes
from caps_rl.sim.render import render_scene
from caps_rl.sim.scene import empty_scene

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
# after the load event, write what the browser made of every image into the DOM (for --dump-dom)
PROBE_JS = """<script>
window.addEventListener('load', () => {
  for (const img of document.images) {
    img.setAttribute('data-natural-width', img.naturalWidth);
    img.setAttribute('data-complete', img.complete);
  }
  document.body.setAttribute('data-loaded', document.images.length);
});
</script></body>"""


def chromium() -> str:
    """The headless browser: $CHROMIUM or the first of BROWSERS on PATH; fails (never skips) when
    there is none, saying how to get it."""
    found = os.environ.get("CHROMIUM") or next(filter(None, map(shutil.which, BROWSERS)), None)
    if not found:
        pytest.fail(
            "no headless Chromium for the gallery test: install Debian's package "
            "(apt-get install -y chromium; .ci/run does it in CI) or set CHROMIUM=/path/to/chrome"
        )
    return found


def _run(browser: str, *args: str) -> subprocess.CompletedProcess:
    cmd = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def _scene(n_agents: int, shift: float):
    td = empty_scene()
    for a in range(n_agents):
        td["agents_mask"][a] = True
        td["agents_past"][a, -1] = torch.tensor(
            [12.0 + 11 * a + shift, 3.5 * (a % 3 - 1), 1, 0, 8, 5, 2, 1, float(a == 2)]
        )
    td["map_mask"][:3] = True
    for m in range(3):
        td["map"][m, :, 0] = torch.linspace(-10, 80, 20)
        td["map"][m, :, 1] = 3.5 * (m - 1)
    td["expert_plan"][:, 0] = torch.arange(1, 16) * 2.0
    return td


def _cards() -> list[ClusterCard]:
    spec = [(7, 12, {"cruise": 10, "cut_in": 2}), (3, 40, {"dense": 40}), (11, 5, {"accident": 5})]
    cards = []
    for cid, count, fams in spec:
        exs = [
            Example(png_bytes(render_scene(_scene(1 + (cid + j) % 4, 3.0 * j))), f"ex {j}")
            for j in range(3)
        ]
        cards.append(ClusterCard(cid, count, count / 57, 1 / 3, 1.0, fams, 1, exs))
    return cards


def test_gallery_page_is_sorted_and_self_contained():
    page = gallery_html(_cards(), "run x", ["round 2"])
    ids = re.findall(
        r'<section class="cluster" id="cluster-(\d+)" data-cluster="\d+" '
        r'data-count="(\d+)"',
        page,
    )
    assert ids == [("3", "40"), ("7", "12"), ("11", "5")]  # largest first
    assert page.count("<img ") == 9 and page.count('src="data:image/png;base64,') == 9
    assert "http://" not in page and "https://" not in page  # nothing to fetch
    assert "cruise 83%, cut_in 17%" in page


def test_gallery_renders_in_headless_chromium(tmp_path):
    from PIL import Image

    browser = chromium()
    page = gallery_html(_cards(), "run x", ["round 2"])
    html_file = tmp_path / "clusters.html"
    html_file.write_text(page, encoding="utf-8")
    shot = tmp_path / "shot.png"
    res = _run(browser, "--window-size=1200,1400", f"--screenshot={shot}", html_file.as_uri())
    assert shot.is_file(), res.stderr[-2000:]
    with Image.open(shot) as im:
        img = np.asarray(im.convert("RGB"))
    assert img.shape[:2] == (1400, 1200)
    # the bird's-eye examples are on screen: the ego (green) and the agents (blue) are painted
    for rgb in ((44, 160, 44), (76, 146, 195)):  # tab:green, tab:blue at alpha 0.8 on white
        assert (np.abs(img.astype(int) - np.array(rgb)).sum(axis=2) < 40).sum() > 100, rgb

    probed = tmp_path / "probed.html"
    probed.write_text(page.replace("</body>", PROBE_JS), encoding="utf-8")
    res = _run(browser, "--virtual-time-budget=5000", "--dump-dom", probed.as_uri())
    dom = res.stdout
    assert 'data-loaded="9"' in dom, (dom[:500], res.stderr[-2000:])
    widths = re.findall(r'data-natural-width="(\d+)"', dom)
    expected = Image.open(__import__("io").BytesIO(_cards()[0].examples[0].png)).size[0]
    assert len(widths) == 9 and all(int(w) == expected for w in widths), widths
    order = re.findall(r'<section class="cluster" id="cluster-(\d+)"', dom)
    assert order == ["3", "7", "11"]
