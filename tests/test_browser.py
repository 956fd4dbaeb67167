"""The explorer page in a real browser, without a network: Debian's headless Chromium, driven through its DevTools
protocol (lightning_pdiff.testing.browser). Skipped, with the install line, where Chromium is missing."""

from __future__ import annotations

from pathlib import Path

import pytest

from lightning_pdiff.testing.browser import INSTALL, Browser, chromium_path, distinct_colours, explorer_walkthrough

pytestmark = pytest.mark.skipif(chromium_path() is None, reason=f"chromium is not installed: {INSTALL}")


@pytest.fixture(scope="module")
def page(tmp_path_factory) -> Path:
    """An explorer page of a small walker2d archive (the replay tests' rollout shape: 1 policy, 1 episode, 50 steps)."""
    from lightning_pdiff.archive import PolicySpec, save_archive
    from lightning_pdiff.cli.main import main
    from lightning_pdiff.testing.fixtures import make_archive

    d = tmp_path_factory.mktemp("browser")
    archive = make_archive(30, PolicySpec(17, 6, (16, 16)), grid_dims=(10, 10), seed=2, episode_length=50)
    path = save_archive(archive, d / "walker2d_small.safetensors")
    assert main(["explore", "--archive", str(path), "--out", str(d / "page"), "--chunk-size", "1",
                 "--cells", "6"]) == 0
    return d / "page" / "index.html"


@pytest.mark.slow
def test_the_heatmap_draws_and_a_click_plays_a_replay_offline(page, tmp_path):
    with Browser() as browser:
        seen = explorer_walkthrough(browser, page)
        errors, requests = list(browser.errors), list(browser.requests)
    assert seen["heatmap_colours"] > 10, "the heatmap's cells are drawn in their colours"
    assert seen["images"] == 1, "the elite's replay is shown (no model: no second one)"
    first, second = seen["first"], seen["second"]
    assert distinct_colours(first) > 10 and distinct_colours(second) > 10, "neither screenshot is blank"
    assert first != second, "the replay moves"
    assert errors == [], errors
    assert requests and all(url.startswith(("file:", "data:")) for url in requests), requests
    for name in ("page", "first", "second"):
        (tmp_path / f"{name}.png").write_bytes(seen[name])


@pytest.mark.slow
def test_a_served_page_rolls_out_a_clicked_cell_on_request(page):
    """``pdiff explore --serve``: a cell without a precomputed replay is rolled out by the localhost server."""
    import threading

    from lightning_pdiff.archive import load_archive
    from lightning_pdiff.explore import Explorer, make_server
    from lightning_pdiff.testing.browser import served_walkthrough

    archive = load_archive(page.parent.parent / "walker2d_small.safetensors")
    explorer = Explorer(archive, {"name": "walker2d", "backend": "spring", "episode_length": 50}, chunk_size=1)
    server = make_server(explorer, page.parent, port=0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    base = f"http://127.0.0.1:{server.server_address[1]}/"
    try:
        with Browser() as browser:
            seen = served_walkthrough(browser, base + "index.html")
            errors, requests = list(browser.errors), list(browser.requests)
    finally:
        server.shutdown()
        server.server_close()
    assert seen["images"] == 1 and distinct_colours(seen["screenshot"]) > 10
    assert errors == [], errors
    assert f"{base}api/cell?c={seen['cell']}" in requests
    assert all(url.startswith((base, "data:")) for url in requests), requests


@pytest.mark.slow
def test_a_rendered_episode_plays_offline(page, tmp_path):
    """``pdiff sample --render``'s page (render_episode_html): its replay moves in the browser, nothing is fetched."""
    import time

    import torch

    from lightning_pdiff.archive import load_archive
    from lightning_pdiff.deploy import DeployedPolicy, render_episode_html
    from lightning_pdiff.testing.browser import file_url

    archive = load_archive(page.parent.parent / "walker2d_small.safetensors")
    policy = DeployedPolicy.from_flat(archive.spec, *(torch.from_numpy(a[0].copy()) for a in
                                                      (archive.params, archive.obs_mean, archive.obs_var)),
                                      metadata={"env": {"name": "walker2d", "episode_length": 50}})
    episode = render_episode_html(policy, tmp_path / "episode.html")
    with Browser() as browser:
        browser.open(file_url(episode.path))
        browser.wait_for("[...document.images].every(i => i.complete && i.naturalWidth > 0)")
        clip = browser.evaluate("(() => { const r = document.images[0].getBoundingClientRect(); "
                                "return {x: r.left, y: r.top, width: r.width, height: r.height}; })()")
        first = second = browser.screenshot(clip)
        deadline = time.monotonic() + 120
        while second == first and time.monotonic() < deadline:
            browser.pump(0.25)
            second = browser.screenshot(clip)
        errors, requests = list(browser.errors), list(browser.requests)
    assert first != second and distinct_colours(first) > 10
    assert errors == [] and all(url.startswith(("file:", "data:")) for url in requests), (errors, requests)
