"""The archive explorer: a page that shows what an archive's policies, and a model's, do (``pdiff explore``).

:func:`build_explorer` writes ``DIR/index.html`` and ``DIR/replays/*.webp``: the archive's heatmap (the best
objective per cell; for more than two measures, the best over the other measures, drawn over the first two), and
replays for a subset of cells, the best elite of each region of a CVT of measure space
(:func:`~lightning_pdiff.archive.cvt.cvt_subset`), which keeps the folder small. With a measure-conditioned LDM,
each of those cells also gets the model's policy for the elite's measures, rolled out the same way; the cells
the model's policies land in (their measured measures) are marked on the heatmap. Clicking a cell shows the
elite's replay and the model's side by side, with the measures and return each episode measured.

The page loads nothing from anywhere else (its script and style are inline, the replays are animated WebP images
drawn on the CPU by :mod:`lightning_pdiff.replay`), so it works opened from ``file://`` without a network.
:func:`serve` serves the same folder on localhost with one more route, ``api/cell?c=N``: a cell without a
precomputed replay is rolled out on request (its elite, and with an LDM the model's policy for it), and an empty
cell, with an LDM, gets a policy sampled for the measures of the cell's centre.

Every replay is one deterministic episode (the mean action) from the evaluator's first reset for ``seed``: the
``recorded`` variant of the rollout core (:mod:`lightning_pdiff.evaluation.rollout`), one compiled program for the
page and the server.
"""

from __future__ import annotations

import dataclasses
import html
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lightning_pdiff.archive import files

if TYPE_CHECKING:
    from lightning_pdiff.archive import Archive
    from lightning_pdiff.models.loading import LoadedModel
    from lightning_pdiff.replay import Replay

PAGE = "index.html"
REPLAYS = "replays"


def _grid2d(archive: Archive) -> tuple[tuple[int, int], np.ndarray]:
    """The heatmap's ``(nx, ny)`` and each elite's flat 2-D cell ``i * ny + j`` over the first two measures (a
    one-measure grid is drawn as one row)."""
    dims = archive.grid.dims
    idx = np.unravel_index(archive.cell_indices(), dims)
    if len(dims) == 1:
        return (dims[0], 1), idx[0].astype(np.int64)
    return (dims[0], dims[1]), (idx[0] * dims[1] + idx[1]).astype(np.int64)


def _cell_of(archive: Archive, measures: np.ndarray) -> np.ndarray:
    """The heatmap cell of each row of ``measures`` ``(N, k)``."""
    dims = archive.grid.dims
    idx = np.unravel_index(archive.grid.cell_index(np.asarray(measures, dtype=np.float64)), dims)
    return (idx[0] * (dims[1] if len(dims) > 1 else 1) + (idx[1] if len(dims) > 1 else 0)).astype(np.int64)


@dataclasses.dataclass(frozen=True)
class BuiltPage:
    """What :func:`build_explorer` wrote.

    Attributes:
        path: The page.
        cells: Cells with precomputed replays.
        replays: Replay images written.
        total_bytes: Bytes of the page and its images.
        seconds: Wall time of the build (rollouts, drawing, writing).
    """

    path: Path
    cells: int
    replays: int
    total_bytes: int
    seconds: float


class Explorer:
    """Rolls out and draws replays of an archive's elites and, given an LDM, of the model's policies.

    Args:
        archive: The archive (its env must fit its policies).
        env: Env name, backend and episode length of the replays (``{"name", "backend", "episode_length"}``).
        loaded: A measure-conditioned LDM (or ``None``).
        seed: The episodes' reset seed and the LDM's sampling seed.
        chunk_size: Policies per compiled rollout call.
        sampling: The LDM's sampling settings (``guidance_scale``, ``num_steps``, ``sampler``).

    Raises:
        ValueError: a text-conditioned model, or one whose measure count differs from the archive's.
    """

    def __init__(self, archive: Archive, env: dict[str, Any], loaded: LoadedModel | None = None, seed: int = 0,
                 chunk_size: int = 8, sampling: dict[str, Any] | None = None) -> None:
        from lightning_pdiff.evaluation.evaluator import Evaluator

        if loaded is not None:
            if loaded.conditioning != "measures":
                raise ValueError(f"{loaded.path}: pdiff explore asks the model for a cell's measures, so it needs a "
                                 f"measure-conditioned LDM (this one is conditioned on {loaded.conditioning})")
            if loaded.model.hparams.measure_dim != archive.measure_dim:
                raise ValueError(f"{loaded.path}: the model expects {loaded.model.hparams.measure_dim} measures, "
                                 f"the archive has {archive.measure_dim}")
        if chunk_size < 1:
            raise ValueError(f"--chunk-size must be at least 1, got {chunk_size}")
        self.archive, self.env_settings, self.loaded, self.seed = archive, dict(env), loaded, int(seed)
        self.sampling = dict(sampling or {})
        self.evaluator = Evaluator(env["name"], archive.spec, num_policies=chunk_size, num_episodes=1,
                                   episode_length=env["episode_length"], backend=env["backend"],
                                   chunk_size=chunk_size, record=True)
        self.shape, self.elite_cells = _grid2d(archive)
        objectives = np.asarray(archive.objectives, dtype=np.float64)
        best: dict[int, int] = {}
        for row in np.argsort(-objectives, kind="stable"):
            best.setdefault(int(self.elite_cells[row]), int(row))
        self.best_elite = best  # heatmap cell -> the row of its best elite

    # ----------------------------------------------------------------------------------------------- rollouts
    def _replays(self, params: np.ndarray, mean: np.ndarray, var: np.ndarray) -> list[Replay]:
        from lightning_pdiff.replay import render_replays

        result = self.evaluator.evaluate(params, mean, var, seed=self.seed)
        return render_replays(self.evaluator.env, result)

    def elite_replays(self, rows: Sequence[int]) -> list[Replay]:
        """Replays of the archive's elites ``rows``."""
        a, rows = self.archive, np.asarray(rows, dtype=np.int64)
        return self._replays(np.asarray(a.params[rows]), np.asarray(a.obs_mean[rows]), np.asarray(a.obs_var[rows]))

    def model_replays(self, measures: np.ndarray) -> list[Replay]:
        """Replays of the LDM's policies for ``measures`` ``(n, k)`` (one policy each, sampled with ``seed``)."""
        import torch

        if self.loaded is None:
            raise ValueError("no model: pass --checkpoint with an LDM")
        generated = self.loaded.model.generate(measures=torch.as_tensor(np.asarray(measures), dtype=torch.float32),
                                               seed=self.seed, **self.sampling)
        params, mean, var = generated.numpy()
        return self._replays(params, mean, var)

    def cell_centre(self, cell: int) -> np.ndarray:
        """The measures a model is asked for in heatmap cell ``cell``: the cell's centre in the first two
        measures, the archive's median in any others."""
        g = self.archive.grid
        nx, ny = self.shape
        i, j = divmod(int(cell), ny)
        lo, up, dims = np.asarray(g.lower), np.asarray(g.upper), np.asarray(g.dims)
        m = np.median(np.asarray(self.archive.measures, dtype=np.float64), axis=0)
        m[0] = lo[0] + (i + 0.5) * (up[0] - lo[0]) / dims[0]
        if len(dims) > 1:
            m[1] = lo[1] + (j + 0.5) * (up[1] - lo[1]) / dims[1]
        return m

    def cell_entry(self, cell: int, elite: Replay | None, model: Replay | None, src: dict[str, str] | None = None
                   ) -> dict[str, Any]:
        """What the page shows for a cell: its elite's and the model's replays with their measured facts (image
        sources: ``src`` where given, else data URIs)."""
        entry: dict[str, Any] = {}
        row = self.best_elite.get(int(cell))
        if elite is not None and row is not None:
            entry["elite"] = {**elite.facts(), "row": row,
                              "archive_measures": [round(float(x), 4) for x in self.archive.measures[row]],
                              "archive_objective": round(float(self.archive.objectives[row]), 3),
                              "src": (src or {}).get("elite") or elite.data_uri()}
        if model is not None:
            asked = (self.archive.measures[row] if row is not None else self.cell_centre(cell))
            entry["model"] = {**model.facts(), "asked": [round(float(x), 4) for x in asked],
                              "cell": int(_cell_of(self.archive, np.asarray([model.measures]))[0]),
                              "src": (src or {}).get("model") or model.data_uri()}
        return entry

    def cell_on_request(self, cell: int) -> dict[str, Any]:
        """A cell's entry rolled out now (the server's ``api/cell``).

        Raises:
            ValueError: an empty cell and no model, or a cell outside the grid.
        """
        nx, ny = self.shape
        if not 0 <= cell < nx * ny:
            raise ValueError(f"cell {cell} is outside the {nx} x {ny} grid")
        row = self.best_elite.get(int(cell))
        if row is None and self.loaded is None:
            raise ValueError("this cell holds no elite; with an LDM (--checkpoint) a policy is sampled for it")
        elite = self.elite_replays([row])[0] if row is not None else None
        asked = self.archive.measures[row] if row is not None else self.cell_centre(cell)
        model = self.model_replays(np.asarray([asked]))[0] if self.loaded is not None else None
        return self.cell_entry(cell, elite, model)


# ------------------------------------------------------------------------------------------------------ page
def page_data(explorer: Explorer, entries: dict[int, dict[str, Any]], filled: Sequence[int]) -> dict[str, Any]:
    """The JSON the page draws from."""
    from matplotlib import colormaps

    a = explorer.archive
    nx, ny = explorer.shape
    objective: list[float | None] = [None] * (nx * ny)
    for cell, row in explorer.best_elite.items():
        objective[cell] = round(float(a.objectives[row]), 3)
    viridis = colormaps["viridis"]
    palette = ["#" + "".join(f"{int(round(255 * c)):02x}" for c in viridis(i / 255)[:3]) for i in range(256)]
    env = explorer.env_settings
    return {
        "title": f"{Path(a.source).name if a.source else 'archive'}: {len(a):,} elites, {env['name']}",
        "env": env,
        "shape": [nx, ny],
        "lower": list(a.grid.lower[:2]),
        "upper": list(a.grid.upper[:2]),
        "measure_dim": a.measure_dim,
        "objective": objective,
        "palette": palette,
        "entries": {str(c): e for c, e in entries.items()},
        "filled": sorted({int(c) for c in filled}),
        "model": None if explorer.loaded is None else Path(explorer.loaded.path).name,
        "seed": explorer.seed,
    }


def build_explorer(explorer: Explorer, out: str | Path, cells: int = 50, cvt_seed: int = 0,
                   overwrite: bool = False) -> BuiltPage:
    """Write the explorer page for ``explorer`` into folder ``out`` (module docstring).

    Args:
        explorer: The archive (and model) to show.
        out: The folder (made if missing).
        cells: CVT regions whose best elites get precomputed replays (0: none; the page then needs :func:`serve`
            to show any replay).
        cvt_seed: Seed of the CVT.
        overwrite: Replace an existing page.

    Raises:
        FileExistsError: ``out/index.html`` exists and ``overwrite`` is false.
    """
    from lightning_pdiff.archive.cvt import cvt_subset

    start = time.perf_counter()
    out = Path(out)
    files.check_destination(out / PAGE, overwrite)
    rows = cvt_subset(explorer.archive, cells, seed=cvt_seed) if cells > 0 else np.zeros(0, np.int64)
    # One replay per heatmap cell: two subset elites can share a projected cell when there are more than 2 measures.
    by_cell: dict[int, int] = {}
    for row in rows:
        by_cell.setdefault(int(explorer.elite_cells[row]), int(row))
    cell_ids = sorted(by_cell)
    chosen = [explorer.best_elite[c] for c in cell_ids]
    elites = explorer.elite_replays(chosen) if chosen else []
    models = (explorer.model_replays(np.asarray(explorer.archive.measures)[chosen])
              if chosen and explorer.loaded is not None else [None] * len(chosen))
    total, written = 0, 0
    entries: dict[int, dict[str, Any]] = {}
    filled = []
    for cell, elite, model in zip(cell_ids, elites, models):
        src = {}
        for kind, replay in (("elite", elite), ("model", model)):
            if replay is not None:
                name = f"{REPLAYS}/{kind}_{cell}.webp"
                files.write_atomic(out / name, replay.image)
                src[kind] = name
                total += len(replay.image)
                written += 1
        entries[cell] = explorer.cell_entry(cell, elite, model, src)
        if model is not None and all(np.isfinite(model.measures)):
            filled.append(entries[cell]["model"]["cell"])
    page = render_page(page_data(explorer, entries, filled))
    files.write_atomic(out / PAGE, page.encode("utf-8"))
    total += len(page.encode("utf-8"))
    return BuiltPage(out / PAGE, len(entries), written, total, time.perf_counter() - start)


def render_page(data: dict[str, Any]) -> str:
    """The self-contained HTML page for :func:`page_data`'s ``data``."""
    payload = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    return _PAGE.replace("__TITLE__", html.escape(data["title"])).replace("__DATA__", payload)


_PAGE = r"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>__TITLE__</title>
<link rel="icon" href="data:,">
<style>
body { font: 14px system-ui, sans-serif; margin: 1.2em; color: #1d2733; background: #fff; }
h1 { font-size: 1.25em; margin: 0 0 .6em; }
#wrap { display: flex; gap: 1.5em; align-items: flex-start; flex-wrap: wrap; }
#map { border: 1px solid #9aa6b2; cursor: crosshair; }
#legend { font-size: 12px; color: #4a5765; max-width: 420px; }
#panel { min-width: 500px; }
.pair { display: flex; gap: 1em; }
figure { margin: 0; }
figure img { width: 240px; height: 160px; border: 1px solid #c9d1da; display: block; }
figcaption { font-size: 12px; margin-top: .3em; max-width: 240px; }
#status { color: #6a4b00; min-height: 1.4em; }
</style></head>
<body>
<h1>__TITLE__</h1>
<div id="wrap">
 <div>
  <canvas id="map" width="420" height="420"></canvas>
  <div id="legend"></div>
 </div>
 <div id="panel"><div id="cell">Click a cell of the heatmap.</div><div id="status"></div>
  <div class="pair" id="pair"></div></div>
</div>
<script type="application/json" id="data">__DATA__</script>
<script>
"use strict";
const D = JSON.parse(document.getElementById("data").textContent);
const canvas = document.getElementById("map"), ctx = canvas.getContext("2d");
const [NX, NY] = D.shape, W = canvas.width, H = canvas.height, CW = W / NX, CH = H / NY;
const LIVE = location.protocol === "http:" || location.protocol === "https:";
const objs = D.objective.filter(v => v !== null);
const LO = Math.min(...objs), HI = Math.max(...objs);
const filled = new Set(D.filled);
let selected = -1;
function cellXY(c) { const i = Math.floor(c / NY), j = c % NY; return [i * CW, H - (j + 1) * CH]; }
function draw() {
  ctx.fillStyle = "#f1f3f5"; ctx.fillRect(0, 0, W, H);
  D.objective.forEach((v, c) => {
    if (v === null) return;
    const k = HI > LO ? Math.round(255 * (v - LO) / (HI - LO)) : 128;
    const [x, y] = cellXY(c); ctx.fillStyle = D.palette[k]; ctx.fillRect(x, y, CW + 0.5, CH + 0.5);
  });
  ctx.lineWidth = 1.5; ctx.strokeStyle = "#e0322b";
  filled.forEach(c => { const [x, y] = cellXY(c); ctx.strokeRect(x + 1, y + 1, CW - 2, CH - 2); });
  ctx.fillStyle = "#ffffff"; ctx.strokeStyle = "#1d2733"; ctx.lineWidth = 1;
  Object.keys(D.entries).forEach(k => {
    const [x, y] = cellXY(+k); ctx.beginPath();
    ctx.arc(x + CW / 2, y + CH / 2, Math.max(2, Math.min(CW, CH) / 4), 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
  });
  if (selected >= 0) {
    const [x, y] = cellXY(selected); ctx.strokeStyle = "#000"; ctx.lineWidth = 2.5; ctx.strokeRect(x, y, CW, CH);
  }
}
function fmt(v) { return v.map(x => x.toFixed(2)).join(", "); }
function figure(title, r, lines) {
  const f = document.createElement("figure"), img = document.createElement("img"), cap = document.createElement("figcaption");
  img.src = r.src; img.alt = title; f.className = "replay " + title.split(" ")[0];
  cap.textContent = title + ": return " + r.return.toFixed(1) + ", " + r.length + " of " + D.env.episode_length +
    " steps, measured (" + fmt(r.measures) + ")" + (lines ? "; " + lines : "");
  f.append(img, cap); return f;
}
function show(c, e) {
  const pair = document.getElementById("pair"); pair.replaceChildren();
  if (e.elite) pair.append(figure("elite " + e.elite.row, e.elite,
    "archive: objective " + e.elite.archive_objective.toFixed(1) + ", measures (" + fmt(e.elite.archive_measures) + ")"));
  if (e.model) pair.append(figure("model", e.model, "asked for (" + fmt(e.model.asked) + ")" +
    (e.model.cell === c ? ", landed in this cell" : ", landed in another cell")));
}
function describe(c) {
  const i = Math.floor(c / NY), j = c % NY, v = D.objective[c];
  const lo0 = D.lower[0] + i * (D.upper[0] - D.lower[0]) / NX, lo1 = NY > 1 ? D.lower[1] + j * (D.upper[1] - D.lower[1]) / NY : 0;
  return "cell (" + i + ", " + j + "), measures from (" + lo0.toFixed(2) + ", " + lo1.toFixed(2) + "): " +
    (v === null ? "empty" : "best objective " + v.toFixed(1));
}
function status(t) { document.getElementById("status").textContent = t; }
function select(c) {
  selected = c; draw();
  document.getElementById("cell").textContent = describe(c);
  document.getElementById("pair").replaceChildren(); status("");
  const e = D.entries[String(c)];
  if (e) { show(c, e); return; }
  if (!LIVE) {
    status(D.objective[c] === null
      ? "Empty cell. Serve the page (pdiff explore ... --checkpoint LDM --serve) to sample a policy for it."
      : "No precomputed replay here (white dots have one). Serve the page (pdiff explore ... --serve) to roll this cell out.");
    return;
  }
  status("rolling out ...");
  fetch("api/cell?c=" + c).then(r => r.json().then(j => [r.ok, j])).then(([ok, j]) => {
    if (selected !== c) return;
    if (!ok) { status(j.error); return; }
    D.entries[String(c)] = j; status(""); show(c, j); draw();
    if (j.model) { filled.add(j.model.cell); draw(); }
  }).catch(err => status("the server did not answer: " + err));
}
canvas.addEventListener("click", ev => {
  const r = canvas.getBoundingClientRect();
  const i = Math.floor((ev.clientX - r.left) / r.width * NX), j = Math.floor((1 - (ev.clientY - r.top) / r.height) * NY);
  if (i >= 0 && i < NX && j >= 0 && j < NY) select(i * NY + j);
});
document.getElementById("legend").textContent = "Colour: best objective per cell, " + LO.toFixed(1) + " (dark) to " +
  HI.toFixed(1) + " (yellow); x: measure 0, y: measure 1" + (D.measure_dim > 2 ? " (best over the other measures)" : "") +
  ". White dots: precomputed replays. " + (D.model ? "Red squares: cells the model's policies (" + D.model +
  ") landed in. " : "") + "Replays: one deterministic episode, seed " + D.seed + ".";
draw();
</script>
</body></html>
"""


# ---------------------------------------------------------------------------------------------------- server
def make_server(explorer: Explorer, folder: str | Path, port: int = 8765, host: str = "127.0.0.1") -> Any:
    """An ``http.server.HTTPServer`` of ``folder`` (a built page) on ``host:port`` with the ``api/cell`` route
    (module docstring); one request at a time, as the rollouts run in the serving thread. ``port`` 0: any free one.
    """
    import functools
    import http.server
    import urllib.parse

    cache: dict[int, dict[str, Any]] = {}

    class Handler(http.server.SimpleHTTPRequestHandler):
        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
            pass

        def do_GET(self) -> None:  # noqa: N802 - the base class's name
            url = urllib.parse.urlparse(self.path)
            if url.path.rstrip("/").endswith("api/cell"):
                self._cell(urllib.parse.parse_qs(url.query))
            else:
                super().do_GET()

        def _cell(self, query: dict[str, list[str]]) -> None:
            try:
                value = query.get("c", [""])[0]
                try:
                    cell = int(value)
                except ValueError:
                    raise ValueError(f"c={value!r} is not a cell number") from None
                if cell not in cache:
                    cache[cell] = explorer.cell_on_request(cell)
                body, code = json.dumps(cache[cell]), 200
            except ValueError as e:
                body, code = json.dumps({"error": str(e)}), 400
            data = body.encode("utf-8")
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

    return http.server.HTTPServer((host, port), functools.partial(Handler, directory=str(folder)))


def serve(explorer: Explorer, folder: str | Path, port: int = 8765, host: str = "127.0.0.1",
          ready: Any = None) -> None:
    """Serve ``folder`` with :func:`make_server` until interrupted (Ctrl-C).

    Args:
        explorer: The archive and model behind the page.
        folder: The page's folder.
        port: TCP port (0: any free one).
        host: Address to listen on (localhost by default: the server runs rollouts for whoever asks).
        ready: Called with the server's ``(host, port)`` once it listens.
    """
    server = make_server(explorer, folder, port, host)
    try:
        if ready is not None:
            ready(server.server_address[:2])
        server.serve_forever()
    finally:
        server.server_close()
