"""``render_mode="rgb_array"`` pictures, drawn with numpy alone (no
graphics dependency): the platoon on its road and the traffic grid."""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

ROAD = (90, 90, 90)
LEAD = (245, 245, 245)
VEHICLE = (40, 120, 250)
COLLIDED = (230, 40, 40)
SPEED_BAR = (250, 200, 40)
BACKGROUND = (30, 110, 50)

#: Platoon picture size and layout [pixels].
WIDTH, HEIGHT = 640, 96
MARGIN = 16
CAR_W, CAR_H = 6, 14
ROAD_TOP, ROAD_BOTTOM = 40, 64
BAR_BOTTOM, BAR_MAX = 36, 30


def platoon_image(headways: Sequence[float], speeds: Sequence[float], config: Mapping) -> np.ndarray:
    """``[96, 640, 3]`` uint8: the virtual lead (white) at the right, each
    vehicle (blue; red below the collision headway ``h_min``) placed by the
    sum of the headways in front of it, the whole platoon scaled to the
    width; above each vehicle a yellow bar of its speed (full at
    ``v_max``)."""
    h = np.asarray(headways, dtype=np.float64)
    v = np.asarray(speeds, dtype=np.float64)
    img = np.empty((HEIGHT, WIDTH, 3), dtype=np.uint8)
    img[:] = BACKGROUND
    img[ROAD_TOP:ROAD_BOTTOM] = ROAD
    # Distance of each vehicle behind the lead, and the pixel it maps to.
    dist = np.cumsum(np.where(np.isfinite(h), np.maximum(h, 0.0), 0.0))
    span = max(float(dist[-1]) if len(dist) else 0.0, 1e-9)
    usable = WIDTH - 2 * MARGIN - CAR_W
    x_lead = WIDTH - MARGIN - CAR_W
    xs = np.rint(x_lead - usable * dist / span).astype(int)
    top = (ROAD_TOP + ROAD_BOTTOM - CAR_H) // 2
    img[top : top + CAR_H, x_lead : x_lead + CAR_W] = LEAD
    v_max = float(config.get("v_max", 30.0))
    h_min = float(config.get("h_min", 1.0))
    for x, hi, vi in zip(xs, h, v):
        img[top : top + CAR_H, x : x + CAR_W] = COLLIDED if hi < h_min else VEHICLE
        bar = int(round(BAR_MAX * min(max(vi / v_max, 0.0), 1.0))) if np.isfinite(vi) else 0
        if bar:
            img[BAR_BOTTOM - bar : BAR_BOTTOM, x : x + CAR_W] = SPEED_BAR
    return img


#: One colour per signal phase (atsc_v0.PHASES order).
PHASE_COLOURS = ((40, 200, 60), (40, 120, 250), (250, 200, 40), (200, 60, 220), (60, 220, 220))
CELL = 64
JUNCTION = 20


def grid_image(phases: Sequence[int], queues: Sequence[float], side: int) -> np.ndarray:
    """``[64 side, 64 side, 3]`` uint8: the grid's roads, each intersection
    a square in its phase's colour, and a red bar under it for its halting
    vehicles (full at 40)."""
    size = CELL * side
    img = np.empty((size, size, 3), dtype=np.uint8)
    img[:] = BACKGROUND
    mid = CELL // 2
    for k in range(side):
        c = k * CELL + mid
        img[c - 3 : c + 3, :] = ROAD
        img[:, c - 3 : c + 3] = ROAD
    half = JUNCTION // 2
    for i, (p, q) in enumerate(zip(phases, queues)):
        r, c = divmod(i, side)
        y, x = r * CELL + mid, c * CELL + mid
        img[y - half : y + half, x - half : x + half] = PHASE_COLOURS[int(p) % len(PHASE_COLOURS)]
        bar = int(round((CELL - 8) * min(max(float(q) / 40.0, 0.0), 1.0)))
        if bar:
            y0 = y + half + 6
            img[y0 : y0 + 4, c * CELL + 4 : c * CELL + 4 + bar] = COLLIDED
    return img
