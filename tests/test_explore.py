"""``pdiff explore``: the archive explorer's page, its precomputed replays and its localhost server.

Every rollout here is the recorded shape of the replay tests (1 policy per call, 1 episode of 50 steps)."""

from __future__ import annotations

import json
import re
import threading
import urllib.request
from pathlib import Path

import pytest

from lightning_pdiff.cli.main import main


def page_data(page: Path) -> dict:
    return json.loads(re.search(r'<script type="application/json" id="data">(.*?)</script>', page.read_text(),
                                re.S).group(1))


@pytest.fixture(scope="module")
def explored(tiny_models, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("explore") / "page"
    code = main(["explore", "--archive", str(tiny_models["archive"]), "--checkpoint", str(tiny_models["ldm"]),
                 "--out", str(out), "--chunk-size", "1", "--cells", "8"])
    assert code == 0
    return out


@pytest.mark.slow
def test_the_page_has_the_heatmap_and_a_replay_pair_per_precomputed_cell(explored, tiny_models):
    from lightning_pdiff.archive import load_archive

    archive = load_archive(tiny_models["archive"])
    data = page_data(explored / "index.html")
    assert data["shape"] == [10, 10]
    occupied = [v for v in data["objective"] if v is not None]
    assert len(occupied) == len(archive)  # one elite per cell in this archive
    assert max(occupied) == pytest.approx(float(archive.objectives.max()), abs=1e-3)
    assert 1 <= len(data["entries"]) <= 8
    for cell, entry in data["entries"].items():
        for kind in ("elite", "model"):
            image = explored / entry[kind]["src"]
            assert image.read_bytes()[8:12] == b"WEBP"
            assert 1 <= entry[kind]["length"] <= 50 and len(entry[kind]["measures"]) == 2
        assert data["objective"][int(cell)] == pytest.approx(entry["elite"]["archive_objective"], abs=1e-3)
        assert entry["model"]["asked"] == entry["elite"]["archive_measures"]
    # The marked cells are where the model's policies landed.
    assert sorted({e["model"]["cell"] for e in data["entries"].values()}) == data["filled"]
    html = (explored / "index.html").read_text()
    assert "http://" not in html.replace('location.protocol === "http:"', "") and "<script src" not in html


@pytest.mark.slow
def test_the_server_rolls_out_an_empty_cell_with_the_model(explored, tiny_models):
    from lightning_pdiff.archive import load_archive
    from lightning_pdiff.explore import Explorer, make_server
    from lightning_pdiff.models.loading import load_generator

    archive = load_archive(tiny_models["archive"])
    env = {"name": "walker2d", "backend": "spring", "episode_length": 50}
    explorer = Explorer(archive, env, load_generator(tiny_models["ldm"]), chunk_size=1)
    data = page_data(explored / "index.html")
    empty = data["objective"].index(None)
    server = make_server(explorer, explored, port=0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        base = f"http://127.0.0.1:{server.server_address[1]}/"
        assert b'id="map"' in urllib.request.urlopen(base + "index.html", timeout=60).read()
        reply = json.loads(urllib.request.urlopen(f"{base}api/cell?c={empty}", timeout=600).read())
        assert "elite" not in reply and reply["model"]["src"].startswith("data:image/webp;base64,")
        centre = explorer.cell_centre(empty)
        assert reply["model"]["asked"] == pytest.approx(list(centre), abs=1e-4)
        with pytest.raises(urllib.error.HTTPError) as bad:
            urllib.request.urlopen(f"{base}api/cell?c=100000", timeout=60)
        assert bad.value.code == 400 and "outside" in json.loads(bad.value.read())["error"]
    finally:
        server.shutdown()
        server.server_close()


@pytest.mark.parametrize("extra, problem", [
    (["--cells", "-1"], "--cells must be 0 or more"),
    (["--chunk-size", "0"], "--chunk-size must be at least 1"),
    (["--checkpoint", "ldm_text"], "needs a measure-conditioned LDM"),
    (["--checkpoint", "vae"], "cannot sample policies"),
])
def test_bad_options_are_one_line(tiny_models, tmp_path, capsys, extra, problem):
    extra = [tiny_models.get(x, x) if isinstance(x, str) else x for x in extra]
    code = main(["explore", "--archive", str(tiny_models["archive"]), "--out", str(tmp_path / "p"),
                 *map(str, extra)])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pdiff: error: ") and problem in err[0], err
    assert not (tmp_path / "p" / "index.html").exists()


def test_an_existing_page_is_refused(tiny_models, tmp_path, capsys):
    (tmp_path / "index.html").write_text("mine")
    assert main(["explore", "--archive", str(tiny_models["archive"]), "--out", str(tmp_path)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (tmp_path / "index.html").read_text() == "mine"
