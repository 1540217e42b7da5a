"""Rendering: frame shapes, colours at hand-computed points, exact table shape, overlays, HUD,
GIF files and the human window (SDL dummy driver). All headless."""

from __future__ import annotations

import math
import os

import numpy as np
import pygame
import pytest
from PIL import Image

from cocarry.sim import render
from cocarry.sim.render import Overlays, TableRenderer, Viewer, render_episode_gif, write_gif
from cocarry.sim.scenario import Scenario

SCENE = Scenario(
    table_init=[600.0, 300.0, 0.0],
    goal=[1000.0, 150.0],
    obstacles=[[300.0, 450.0], [900.0, 450.0]],
    obstacle_sizes=[[50.0, 50.0], [80.0, 40.0]],
)


def pixel(img: np.ndarray, x: float, y: float, scale: float = 1.0) -> tuple[int, ...]:
    """Colour of the pixel containing world point (x, y)."""
    return tuple(int(c) for c in img[int(y * scale), int(x * scale)])


@pytest.mark.parametrize("scale, shape", [(1.0, (600, 1200, 3)), (0.5, (300, 600, 3))])
def test_rgb_array_shape_and_dtype(scale: float, shape: tuple[int, int, int]) -> None:
    img = TableRenderer(scale=scale).rgb_array(SCENE, SCENE.table_init)
    assert img.shape == shape and img.dtype == np.uint8 and img.flags.c_contiguous


def test_rgb_array_needs_no_display_and_returns_fresh_arrays() -> None:
    r = TableRenderer()
    a = r.rgb_array(SCENE, [600.0, 300.0, 0.0])
    b = r.rgb_array(SCENE, [400.0, 300.0, 0.0])
    assert not pygame.display.get_init()
    assert not np.array_equal(a, b)  # the first frame was not overwritten by the second


# Hand-computed from the footprint: robot triangle centroid (75.33, 6), human disc (-78, 0),
# body centre (-2.25, 0), placed at (600, 300) with x + u cos + v sin, y - u sin + v cos.
@pytest.mark.parametrize(
    "theta, robot, human, body",
    [
        (0.0, (675.33, 306.0), (522.0, 300.0), (597.75, 300.0)),
        # theta = pi/2: the robot's end points up the screen (smaller y), the human's down.
        (math.pi / 2, (606.0, 224.67), (600.0, 378.0), (600.0, 302.25)),
    ],
)
@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_scene_colours_at_known_points(
    theta: float, robot: tuple, human: tuple, body: tuple, scale: float
) -> None:
    img = TableRenderer(scale=scale).rgb_array(SCENE, [600.0, 300.0, theta])
    assert pixel(img, *robot, scale) == render.ROBOT
    assert pixel(img, *human, scale) == render.HUMAN
    assert pixel(img, *body, scale) == render.TABLE_BODY
    assert pixel(img, 300, 450, scale) == render.OBSTACLE
    assert pixel(img, 900, 450, scale) == render.OBSTACLE
    assert pixel(img, 1000, 150, scale) == render.GOAL
    assert pixel(img, 100, 550, scale) == render.BACKGROUND


def test_obstacle_uses_its_size() -> None:
    img = TableRenderer().rgb_array(SCENE, SCENE.table_init)
    # The 80 x 40 obstacle at (900, 450) spans x in [860, 940), y in [430, 470).
    assert pixel(img, 860.5, 450) == render.OBSTACLE and pixel(img, 939.5, 450) == render.OBSTACLE
    assert pixel(img, 859.5, 450) == render.BACKGROUND
    assert pixel(img, 940.5, 450) == render.BACKGROUND
    assert pixel(img, 900, 430.5) == render.OBSTACLE and pixel(img, 900, 429.5) == render.BACKGROUND
    # The goal X has a hole in each quadrant: (1000 + 30, 150) lies between the two strokes.
    assert pixel(img, 1030, 150) == render.BACKGROUND
    assert pixel(img, 1030, 180) == render.GOAL  # on the down-right diagonal


def _table_part(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Index of the footprint part containing frame point (u, v): 0 disc, 1 body, 2 triangle,
    -1 none; written out from the measured shapes, independent of the renderer."""
    part = np.full(u.shape, -1)
    part[(u + 78.0) ** 2 + v**2 <= 17.5**2] = 0
    du = u - np.clip(u, -46.5, 42.0)
    dv = v - np.clip(v, -19.5, 19.5)
    part[du**2 + dv**2 <= 10.0**2] = 1
    # Triangle (55.5, 17), (94.5, 17), (74, -16): on the inner side of all three edges (the
    # cross products are >= 0 at the centroid (75.3, 6)).
    left = 18.5 * (v - 17.0) + 33.0 * (u - 55.5)  # edge (55.5, 17) -> (74, -16)
    right = 20.5 * (v + 16.0) - 33.0 * (u - 74.0)  # edge (74, -16) -> (94.5, 17)
    part[(v <= 17.0) & (left >= 0) & (right >= 0)] = 2
    return part


@pytest.mark.parametrize("theta", [0.0, 0.7, 2.0 * math.pi / 3, 4.0])
@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_table_pixels_match_the_exact_footprint(theta: float, scale: float) -> None:
    x, y = 600.0, 300.0
    img = TableRenderer(scale=scale).rgb_array(SCENE, [x, y, theta])
    lo = int((x - 110) * scale), int((y - 110) * scale)
    j, i = np.mgrid[lo[1] : lo[1] + int(220 * scale), lo[0] : lo[0] + int(220 * scale)]
    c, s = math.cos(theta), math.sin(theta)

    def part_at(ox: float, oy: float) -> np.ndarray:
        dx, dy = (i + 0.5) / scale - x + ox, (j + 0.5) / scale - y + oy
        return _table_part(dx * c - dy * s, dx * s + dy * c)

    centre = part_at(0.0, 0.0)
    near_edge = np.zeros(centre.shape, bool)
    step = 1.5 / scale  # the drawing may be off by rounding plus the anti-aliased rim
    for a in np.linspace(0, 2 * math.pi, 16, endpoint=False):
        near_edge |= part_at(step * math.cos(a), step * math.sin(a)) != centre
    palette = np.array([render.HUMAN, render.TABLE_BODY, render.ROBOT, render.BACKGROUND])
    expected = palette[centre]  # index -1 -> BACKGROUND
    got = img[j, i]
    wrong = np.any(got != expected, axis=-1) & ~near_edge
    assert not wrong.any(), f"{wrong.sum()} pixels away from an edge have the wrong colour"
    # Area: 962.1 (disc) + 6315.8 (body) + 643.5 (triangle) = 7921.4 world px^2 lies between
    # the pixels of pure part colour and all painted pixels (the rim blends with the ground).
    pure = np.isin(centre, [0, 1, 2]) & np.all(got == expected, axis=-1)
    painted = np.any(got != render.BACKGROUND, axis=-1)
    assert 0.9 * 7921.4 < pure.sum() / scale**2 < 7921.4 < painted.sum() / scale**2


def _horizontal_path(y: float) -> np.ndarray:
    xs = np.linspace(100.0, 500.0, 41)
    return np.stack([xs, np.full_like(xs, y), np.zeros_like(xs)], axis=1)


def test_overlays_paint_along_their_paths() -> None:
    r = TableRenderer()
    plain = r.rgb_array(SCENE, SCENE.table_init)
    ov = Overlays(
        past=_horizontal_path(100.0),
        plans=[_horizontal_path(150.0)[:, :2], _horizontal_path(160.0)],
        chosen=_horizontal_path(200.0),
        ground_truth=_horizontal_path(250.0),
        ghosts=np.array([[200.0, 520.0, 0.0]]),
    )
    img = r.rgb_array(SCENE, SCENE.table_init, overlays=ov)
    for y in (100, 150, 160, 200, 250):
        assert pixel(plain, 300, y) == render.BACKGROUND
    # The newest stretch of the past path is full PAST, the oldest much paler.
    assert pixel(img, 490, 100) == render.PAST
    oldest = np.array(pixel(img, 110, 100))
    assert np.all(oldest > np.array(render.PAST) + 100)
    assert pixel(img, 300, 200) == render.CHOSEN
    assert pixel(img, 300, 250) == render.GROUND_TRUTH
    # Plans blend PLAN over the background with alpha 90/255.
    bg, plan, alpha = np.array(render.BACKGROUND), np.array(render.PLAN[:3]), 90 / 255
    for y in (150, 160):
        assert np.abs(np.array(pixel(img, 300, y)) - (bg + alpha * (plan - bg))).max() <= 2
    # A ghost is a pale table: its human disc at (200 - 78, 520).
    assert pixel(img, 122, 520) == render._mix(render.HUMAN, render.BACKGROUND, 0.7)
    # The live table is drawn on top and unchanged; elsewhere the frame is untouched.
    assert pixel(img, 522, 300) == render.HUMAN
    assert np.array_equal(img[400:, 600:], plain[400:, 600:])


def test_hud_text_is_drawn_top_left() -> None:
    r = TableRenderer()
    plain = r.rgb_array(SCENE, SCENE.table_init)
    img = r.rgb_array(SCENE, SCENE.table_init, text="t = 3.2 s  |  planner 8.1 ms")
    changed = np.any(img != plain, axis=-1)
    rows, cols = np.nonzero(changed)
    assert changed.any() and rows.max() < 40 and cols.max() < 400
    assert np.all(img[rows, cols].sum(axis=1) < plain[rows, cols].sum(axis=1))  # dark text


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"past": np.zeros(5)}, "past"),
        ({"chosen": [[0.0, np.nan], [1.0, 2.0]]}, "chosen"),
        ({"plans": [np.zeros((4, 2)), np.zeros((4, 1))]}, "plans[1]"),
        ({"ghosts": np.zeros((2, 2))}, "ghosts"),
    ],
)
def test_bad_overlays_raise_naming_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field.replace("[", r"\[")):
        Overlays(**kwargs)


def test_bad_pose_and_renderer_arguments_raise() -> None:
    with pytest.raises(ValueError, match="pose"):
        TableRenderer().rgb_array(SCENE, [1.0, 2.0])
    with pytest.raises(ValueError, match="scale"):
        TableRenderer(scale=0.0)
    with pytest.raises(ValueError, match="window"):
        TableRenderer(window=(0, 600))


def _frames(n: int) -> list[np.ndarray]:
    r = TableRenderer(scale=0.25)
    return [r.rgb_array(SCENE, [300.0 + 100.0 * k, 300.0, 0.5 * k]) for k in range(n)]


def test_write_gif_is_readable_multi_frame_and_leaves_no_temp(tmp_path) -> None:
    target = tmp_path / "sub" / "ep.gif"
    frames = _frames(3)
    assert write_gif(frames, target, fps=20) == target
    with Image.open(target) as im:
        assert im.n_frames == 3 and im.size == (300, 150)
        assert im.info["duration"] == 50 and im.info["loop"] == 0
        im.seek(2)
        error = np.abs(np.asarray(im.convert("RGB"), int) - frames[2]).max(axis=-1)
        assert np.mean(error <= 8) > 0.99  # 256-colour palette: close to the frame
    assert os.stat(target).st_mode & 0o777 == 0o644
    write_gif(_frames(2), target)  # overwriting is atomic too
    with Image.open(target) as im:
        assert im.n_frames == 2
    assert os.listdir(target.parent) == ["ep.gif"]


def test_write_gif_rejects_bad_frames_without_leaving_files(tmp_path) -> None:
    frames = _frames(2)
    with pytest.raises(ValueError, match="frame 1"):
        write_gif([frames[0], frames[1][:-1]], tmp_path / "x.gif")
    with pytest.raises(ValueError, match="no frames"):
        write_gif([], tmp_path / "x.gif")
    assert os.listdir(tmp_path) == []


def test_render_episode_gif_frame_count_and_real_time_rate(tmp_path) -> None:
    n = 10
    poses = np.stack([np.linspace(300, 900, n), np.full(n, 300.0), np.linspace(0, 1, n)], axis=1)
    per_pose = [None] * n
    per_pose[9] = Overlays(chosen=_horizontal_path(500.0))
    path = render_episode_gif(SCENE, poses, tmp_path / "ep.gif", every=4, overlays=per_pose)
    with Image.open(path) as im:
        assert im.n_frames == 4  # steps 0, 4, 8 and the last, 9
        assert im.size == (600, 300)
        # Real time is 4 * dt = 133 ms; GIF stores hundredths of a second.
        assert im.info["duration"] == 130
    with pytest.raises(ValueError, match="overlays"):
        render_episode_gif(SCENE, poses, tmp_path / "bad.gif", overlays=per_pose[:3])
    assert sorted(os.listdir(tmp_path)) == ["ep.gif"]


def test_viewer_opens_shows_and_closes_with_dummy_driver(monkeypatch) -> None:
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    viewer = Viewer((300, 150), fps=0)
    try:
        assert pygame.display.get_caption()[0] == "cocarry"
        assert viewer.surface.get_size() == (300, 150)
        frame = TableRenderer(scale=0.25).rgb_array(SCENE, SCENE.table_init)
        assert isinstance(viewer.show(frame), list)
        assert tuple(viewer.surface.get_at((5, 140)))[:3] == render.BACKGROUND
        # Drawing straight onto the window, then show() with no frame.
        TableRenderer(scale=0.25).draw(viewer.surface, SCENE, [600.0, 300.0, 0.0])
        viewer.show()
        assert tuple(viewer.surface.get_at((int(522 * 0.25), 75)))[:3] == render.HUMAN
        viewer.show(pygame.Surface((600, 300)))  # other sizes are scaled to the window
        assert not viewer.closed_by_user
        pygame.event.post(pygame.event.Event(pygame.QUIT))
        events = viewer.show()
        assert viewer.closed_by_user and any(e.type == pygame.QUIT for e in events)
    finally:
        viewer.close()
    assert not pygame.display.get_init()
    viewer.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        viewer.show()
