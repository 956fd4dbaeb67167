"""Replays drawn on the CPU (lightning_pdiff.replay): frames follow the joint positions, the animation is a real
animated WebP, and the page that carries it asks for nothing from elsewhere. No JAX compile here."""

from __future__ import annotations

import io
import json
import re

import numpy as np
import pytest
from PIL import Image

from lightning_pdiff.replay import Replay, SideView, _hull, replay_page


@pytest.fixture(scope="module")
def walker_view():
    from lightning_pdiff.envs import make_env

    env = make_env("walker2d")
    return env, SideView(env.brax_env.sys.mj_model)


def _walk(model, steps: int) -> np.ndarray:
    """Joint positions of a made-up gait: moving forward, legs swinging."""
    q = np.tile(model.qpos0, (steps, 1))
    q[:, 0] = np.linspace(0.0, 2.0, steps)
    q[:, 3] = 0.6 * np.sin(np.linspace(0, 6, steps))
    q[:, 6] = -0.6 * np.sin(np.linspace(0, 6, steps))
    return q


def test_a_frame_draws_the_robot_where_its_joints_put_it(walker_view):
    env, view = walker_view
    q = _walk(env.brax_env.sys.mj_model, 2)
    still = np.asarray(view.frame(q[0]))
    assert still.shape == (160, 240, 3)
    body = (np.abs(still.astype(int) - (196, 120, 60)).sum(-1) < 40)
    assert body.sum() > 80, "the robot's geoms are drawn"
    lifted = q[0].copy()
    lifted[1] += 0.5  # the root 0.5 m higher: the body moves up in the image, by 0.5 m at 60 px/m
    rows = np.flatnonzero(body.any(1))
    rows_up = np.flatnonzero((np.abs(np.asarray(view.frame(lifted)).astype(int) - (196, 120, 60)).sum(-1) < 40).any(1))
    assert abs((rows[0] - rows_up[0]) - 30) <= 3


def test_the_animation_is_an_animated_webp_played_in_real_time(walker_view):
    env, view = walker_view
    q = _walk(env.brax_env.sys.mj_model, 101)
    image, frames = view.animation(q, env.dt)
    img = Image.open(io.BytesIO(image))
    assert img.format == "WEBP" and img.n_frames == frames
    every = round(0.08 / env.dt)
    assert frames == len(range(0, 101, every)) + (100 % every != 0)
    img.seek(0)
    a = np.asarray(img.convert("RGB"))
    img.seek(frames - 1)
    b = np.asarray(img.convert("RGB"))
    assert not np.array_equal(a, b), "the robot moves between the first and the last frame"
    assert img.info.get("duration") == round(every * env.dt * 1000)
    assert len(image) < 60_000


def test_the_page_is_self_contained():
    replay = Replay(b"RIFF0000WEBP", 12.5, 30, (0.25, 0.5), 2)
    page = replay_page("walker2d <test>", [("policy", replay)])
    assert "http://" not in page and "https://" not in page and "<script src" not in page and "<link" not in page
    assert "walker2d &lt;test&gt;" in page and "data:image/webp;base64," in page
    facts = json.loads(re.search(r'id="replays">(.*?)</script>', page, re.S).group(1))
    assert facts == [{"caption": "policy", "return": 12.5, "length": 30, "measures": [0.25, 0.5]}]


def test_hull_of_projected_box_corners():
    square = [(0, 0), (1, 0), (1, 1), (0, 1), (0.5, 0.5), (0, 0)]
    assert sorted(_hull(square)) == [(0, 0), (0, 1), (1, 0), (1, 1)]
