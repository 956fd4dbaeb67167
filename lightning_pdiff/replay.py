"""Replays drawn on the CPU, offline: an episode's joint positions become an animated WebP image.

A replay is a side view (camera on the ``-y`` side, looking along ``+y``; ``x`` to the right, ``z`` up) of the
env's MuJoCo model: every capsule, sphere, cylinder and box geom is projected orthographically and drawn with
Pillow, the farthest first, the camera following the torso along ``x`` over a striped floor (so forward motion
shows). Joint positions come from the ``recorded`` rollout (:mod:`lightning_pdiff.evaluation.rollout`); MuJoCo's
own kinematics (``mj_kinematics``) places the geoms. Nothing needs OpenGL, a GPU, a browser viewer or a network,
and an image is a few tens of kB: a page that embeds it plays from ``file://`` on a machine without internet.

:func:`replay_page` wraps one or more replays into a self-contained HTML page (``pdiff sample --render``); the
archive explorer (:mod:`lightning_pdiff.explore`) embeds the same images.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import io
import json
from collections.abc import Sequence
from typing import Any

import numpy as np

#: Frames per second of a replay: one frame per this many seconds of simulated time, played in real time.
FRAME_SECONDS = 0.08

#: MuJoCo geom type codes (``mjtGeom``) the renderer draws.
_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX = 0, 2, 3, 4, 5, 6

_SKY = (238, 243, 248)
_FLOOR = (205, 212, 220)
_FLOOR_STRIPE = (186, 194, 204)
_BODY = (196, 120, 60)
_BODY_FAR = (120, 80, 50)


@dataclasses.dataclass(frozen=True)
class Replay:
    """One rendered episode.

    Attributes:
        image: The animated WebP (or GIF).
        episode_return: Return up to and including the first ``done``.
        length: Steps until the first ``done`` (at most the episode length).
        measures: Feet-contact fractions over those steps.
        frames: Frames in the image.
    """

    image: bytes
    episode_return: float
    length: int
    measures: tuple[float, ...]
    frames: int

    def data_uri(self) -> str:
        return "data:image/webp;base64," + base64.b64encode(self.image).decode("ascii")

    def facts(self) -> dict[str, Any]:
        """Return, length and measures, for a page's JSON."""
        return {"return": round(self.episode_return, 3), "length": self.length,
                "measures": [round(m, 4) for m in self.measures]}


class SideView:
    """Draws a MuJoCo model's geoms from the side, one frame per joint-position vector.

    Args:
        mj_model: The env's ``mujoco.MjModel`` (``env.brax_env.sys.mj_model``).
        width: Image width, pixels.
        height: Image height, pixels.
        metres_wide: Metres of the scene across the image.
        supersample: Drawn at this many times the size, then reduced (smooth edges).
    """

    def __init__(self, mj_model: Any, width: int = 240, height: int = 160, metres_wide: float = 4.0,
                 supersample: int = 2) -> None:
        import mujoco

        self._mujoco = mujoco
        self.model = mj_model
        self.data = mujoco.MjData(mj_model)
        self.width, self.height, self.ss = int(width), int(height), int(supersample)
        self.scale = self.width * self.ss / float(metres_wide)  # pixels per metre, supersampled
        self.ground_px = (self.height - 24) * self.ss
        names = [mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_GEOM, i) or "" for i in range(mj_model.ngeom)]
        self._geoms = [i for i in range(mj_model.ngeom) if int(mj_model.geom_type[i]) in
                       (_SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX)]
        self._far_side = {i for i in self._geoms if "left" in names[i].lower()}
        # The body the camera follows: the first body below the world (the torso of every locomotion env here).
        self._root = 1 if mj_model.nbody > 1 else 0

    def _px(self, p: np.ndarray, cx: float) -> tuple[float, float]:
        return ((p[0] - cx) * self.scale + self.width * self.ss / 2, self.ground_px - p[2] * self.scale)

    def frame(self, qpos: np.ndarray) -> Any:
        """The image (a ``PIL.Image``) of the model at joint positions ``qpos`` ``(nq,)``."""
        from PIL import Image, ImageDraw

        m, d = self.model, self.data
        d.qpos[:] = np.asarray(qpos, dtype=np.float64)
        self._mujoco.mj_kinematics(m, d)
        cx = float(d.xpos[self._root][0])
        w, h = self.width * self.ss, self.height * self.ss
        img = Image.new("RGB", (w, h), _SKY)
        draw = ImageDraw.Draw(img)
        draw.rectangle([0, self.ground_px, w, h], fill=_FLOOR)
        stripe = 0.5  # metres: alternate floor stripes, so the camera's motion shows
        first = int(np.floor((cx - w / 2 / self.scale) / stripe))
        for k in range(first, first + int(w / self.scale / stripe) + 2):
            if k % 2 == 0:
                x0 = self._px(np.array([k * stripe, 0.0, 0.0]), cx)[0]
                draw.rectangle([x0, self.ground_px, x0 + stripe * self.scale, h], fill=_FLOOR_STRIPE)
        # Farthest first: the camera looks along +y, so a larger y is farther away.
        for i in sorted(self._geoms, key=lambda g: -float(d.geom_xpos[g][1])):
            self._draw_geom(draw, i, cx)
        return img.resize((self.width, self.height), Image.LANCZOS) if self.ss > 1 else img

    def _draw_geom(self, draw: Any, i: int, cx: float) -> None:
        m, d = self.model, self.data
        kind, size = int(m.geom_type[i]), m.geom_size[i]
        pos, rot = d.geom_xpos[i], d.geom_xmat[i].reshape(3, 3)
        colour = _BODY_FAR if i in self._far_side else _BODY
        outline = tuple(int(c * 0.6) for c in colour)
        if kind in (_CAPSULE, _CYLINDER):
            axis = rot[:, 2] * size[1]
            a, b = self._px(pos - axis, cx), self._px(pos + axis, cx)
            r = size[0] * self.scale
            draw.line([a, b], fill=outline, width=max(1, int(round(2 * r + 2 * self.ss))))
            draw.line([a, b], fill=colour, width=max(1, int(round(2 * r))))
            if kind == _CAPSULE:
                for x, y in (a, b):
                    draw.ellipse([x - r, y - r, x + r, y + r], fill=colour)
        elif kind in (_SPHERE, _ELLIPSOID):
            r = float(np.mean(size[:3] if kind == _ELLIPSOID else size[:1])) * self.scale
            x, y = self._px(pos, cx)
            draw.ellipse([x - r, y - r, x + r, y + r], fill=colour, outline=outline, width=self.ss)
        else:  # box: the convex hull of its projected corners
            signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
            corners = pos + (signs * size[:3]) @ rot.T
            draw.polygon(_hull([self._px(c, cx) for c in corners]), fill=colour, outline=outline)

    def animation(self, qpos: np.ndarray, dt: float, frame_seconds: float = FRAME_SECONDS,
                  fmt: str = "WEBP") -> tuple[bytes, int]:
        """An animated image of ``qpos`` ``(T, nq)`` (one row per step of ``dt`` seconds), played in real time.

        Args:
            qpos: Joint positions, one row per step.
            dt: Seconds per step.
            frame_seconds: Simulated seconds per frame (every ``round(frame_seconds / dt)``-th step is drawn, and the
                last one).
            fmt: ``WEBP`` (pages) or ``GIF`` (TensorBoard, which shows GIF, PNG and JPEG images only).

        Returns:
            The image's bytes and its number of frames.
        """
        from PIL import Image

        qpos = np.asarray(qpos)
        every = max(1, int(round(frame_seconds / dt)))
        rows = list(range(0, len(qpos), every))
        if rows[-1] != len(qpos) - 1:
            rows.append(len(qpos) - 1)  # the last state (a fall, say) is always shown
        frames = [self.frame(qpos[r]) for r in rows]
        if len(frames) == 1:
            frames.append(frames[0].copy())  # a still image would not be "animated"; keep one format
        buf = io.BytesIO()
        ms = max(20, int(round(every * dt * 1000)))
        options = {"quality": 70, "method": 4} if fmt == "WEBP" else {"optimize": True}
        frames[0].save(buf, format=fmt, save_all=True, append_images=frames[1:], duration=ms, loop=0, **options)
        # The encoder may merge identical frames: count what the image holds.
        return buf.getvalue(), int(getattr(Image.open(io.BytesIO(buf.getvalue())), "n_frames", 1))


def _hull(points: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """The convex hull of 2-D points, counter-clockwise (monotone chain)."""
    pts = sorted(set(points))
    if len(pts) <= 2:
        return list(pts)

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    upper: list[tuple[float, float]] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return lower[:-1] + upper[:-1]


_RENDERERS: dict[tuple[int, int, int], SideView] = {}


def side_view(env: Any, width: int = 240, height: int = 160) -> SideView:
    """The process's :class:`SideView` of a :class:`~lightning_pdiff.envs.LocomotionEnv` (one per env and size)."""
    key = (id(env), int(width), int(height))
    if key not in _RENDERERS:
        _RENDERERS[key] = SideView(env.brax_env.sys.mj_model, width, height)
    return _RENDERERS[key]


def render_replays(env: Any, result: Any, rows: Sequence[int] | None = None, episode: int = 0,
                   width: int = 240, height: int = 160, fmt: str = "WEBP",
                   frame_seconds: float = FRAME_SECONDS) -> list[Replay]:
    """One :class:`Replay` per policy row of a recorded evaluation (``Evaluator(..., record=True)``).

    Args:
        env: The evaluator's env (``evaluator.env``).
        result: Its :class:`~lightning_pdiff.evaluation.evaluator.EvalResult` (with ``qpos``).
        rows: Which policies (default: all).
        episode: Which of each policy's episodes.
        width: Image width, pixels.
        height: Image height, pixels.
        fmt: Image format (:meth:`SideView.animation`).
        frame_seconds: Simulated seconds per frame.

    Raises:
        ValueError: the result was not recorded.
    """
    if result.qpos is None:
        raise ValueError("the evaluation was not recorded: build the Evaluator with record=True")
    view = side_view(env, width, height)
    out = []
    for r in range(len(result.objectives)) if rows is None else rows:
        length = int(result.episode_lengths[r, episode])
        image, frames = view.animation(result.qpos[r, episode, : length + 1], env.dt, frame_seconds, fmt)
        out.append(Replay(image, float(result.episode_returns[r, episode]), length,
                          tuple(float(m) for m in result.episode_measures[r, episode]), frames))
    return out


_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title>
<style>
body {{ font: 14px system-ui, sans-serif; margin: 1.5em; color: #1d2733; background: #fff; }}
figure {{ display: inline-block; margin: 0 1.5em 1em 0; vertical-align: top; }}
figure img {{ width: 480px; image-rendering: auto; border: 1px solid #c9d1da; }}
figcaption {{ margin-top: .4em; }}
</style></head>
<body><h1>{title}</h1>
{figures}
<script type="application/json" id="replays">{facts}</script>
</body></html>
"""


def replay_figure(caption: str, replay: Replay) -> str:
    """An HTML ``<figure>`` with the replay's image and caption (return, length, measures)."""
    measures = ", ".join(f"{m:.2f}" for m in replay.measures)
    return (f'<figure class="replay"><img alt="{html.escape(caption)}" src="{replay.data_uri()}">'
            f"<figcaption>{html.escape(caption)}: return {replay.episode_return:.1f}, {replay.length} steps, "
            f"measures ({measures})</figcaption></figure>")


def replay_page(title: str, replays: Sequence[tuple[str, Replay]]) -> str:
    """A self-contained HTML page showing ``(caption, replay)`` pairs (no script or style from anywhere else)."""
    figures = "\n".join(replay_figure(caption, r) for caption, r in replays)
    facts = json.dumps([{"caption": c, **r.facts()} for c, r in replays]).replace("</", "<\\/")
    return _PAGE.format(title=html.escape(title), figures=figures, facts=facts)


def tensorboard_image(tag: str, replay: Replay, width: int = 240, height: int = 160) -> Any:
    """A TensorBoard ``Summary`` holding an animated GIF replay as an image (TensorBoard's image dashboard shows
    it playing); write it with ``writer._get_file_writer().add_summary(summary, step)``."""
    from tensorboard.compat.proto.summary_pb2 import Summary

    image = Summary.Image(height=height, width=width, colorspace=3, encoded_image_string=replay.image)
    return Summary(value=[Summary.Value(tag=tag, image=image)])
