"""The table's exact shape and the goal marker, measured from the reference sprites.

All coordinates are pixels in the table frame at theta = 0 (x right, y down, origin at the
table centre). A frame point (u, v) sits in the world at
``(x + u cos th + v sin th, y - u sin th + v cos th)`` (see :func:`to_world`), so the robot's
triangle leads along +x at theta = 0 and theta turns the drawing counter-clockwise on screen.

Each part is a convex polygon grown by a radius (a disc is one point grown by its radius; the
body is a rectangle with rounded corners, i.e. a smaller rectangle grown by the corner radius),
which is the form the collision kernels work with.
"""

from __future__ import annotations

import numpy as np

HUMAN_DISC_CENTER = (-78.0, 0.0)
HUMAN_DISC_RADIUS = 17.5

BODY_X = (-56.5, 52.0)
BODY_Y = (-29.5, 29.5)
BODY_CORNER_RADIUS = 10.0

ROBOT_TRIANGLE = ((55.5, 17.0), (94.5, 17.0), (74.0, -16.0))

# Bounding box of the whole 191 x 59 drawing, centred on the table centre. The reference ends
# an episode when this box, rotated with the table, is no longer inside the window.
DRAWING_HALF_EXTENTS = (95.5, 29.5)

# The goal "X": two diagonal strokes of a GOAL_SIZE square, each GOAL_STROKE px wide.
GOAL_SIZE = 92.0
GOAL_STROKE = 13.0

# Convex polygons (vertices counter-clockwise in the maths sense of the frame) and their radii.
_r = BODY_CORNER_RADIUS
TABLE_PARTS: tuple[tuple[np.ndarray, float], ...] = (
    (np.array([HUMAN_DISC_CENTER]), HUMAN_DISC_RADIUS),
    (
        np.array(
            [
                [BODY_X[0] + _r, BODY_Y[0] + _r],
                [BODY_X[1] - _r, BODY_Y[0] + _r],
                [BODY_X[1] - _r, BODY_Y[1] - _r],
                [BODY_X[0] + _r, BODY_Y[1] - _r],
            ]
        ),
        BODY_CORNER_RADIUS,
    ),
    (np.array(ROBOT_TRIANGLE), 0.0),
)

# Radius of a circle about the centre that contains every part: a cheap early-out.
TABLE_BOUND_RADIUS = float(
    max(np.max(np.hypot(poly[:, 0], poly[:, 1])) + radius for poly, radius in TABLE_PARTS)
)


def goal_strokes() -> tuple[np.ndarray, np.ndarray]:
    """The X's two strokes as hexagons about the goal centre: each is the band of half-width
    GOAL_STROKE/2 around one diagonal, cut by the GOAL_SIZE square."""
    h = GOAL_SIZE / 2.0
    w = GOAL_STROKE / 2.0 * np.sqrt(2.0)  # the band's half-width measured along an axis
    down = np.array([[-h, -h], [-h + w, -h], [h, h - w], [h, h], [h - w, h], [-h, -h + w]])
    up = down * np.array([1.0, -1.0])
    return down, up[::-1].copy()


def to_world(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Place frame points (..., 2) at table pose [x, y, theta] (the reference's rule)."""
    x, y, th = pose
    c, s = np.cos(th), np.sin(th)
    u, v = points[..., 0], points[..., 1]
    return np.stack([x + u * c + v * s, y - u * s + v * c], axis=-1)
