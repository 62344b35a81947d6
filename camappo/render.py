"""Top-down RGB frames of the merge scenario, from plain per-vehicle arrays (any backend).

Lanes grey with white lines, the ramp and its obstacle, AVs blue, HDVs yellow, crashed vehicles
red, the attacked AV magenta and, optionally, where its noisy observation puts the vehicles it
sees ("ghosts", magenta outlines). The view is 480 m of road: the whole merge region (spawn area
to past the obstacle) until the AVs' mean x passes 230 m, then it follows them. The vertical
scale is 3x the horizontal one, so that lanes and vehicles stay readable in a frame that holds
the whole region. A legend strip names the colours; the caption gives the time and K.
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw

from camappo.scenario import Scenario
from camappo.sim import road

VIEW = 480.0  # m of road shown
WIDTH = 960  # pixels
SCALE_X = WIDTH / VIEW  # pixels per metre along the road
SCALE_Y = 3 * SCALE_X  # pixels per metre across it (exaggerated)
ROAD_TOP, ROAD_BOTTOM = -4.0, 19.0  # m of world y in the picture (lane 0 edge to the ramp)
LEGEND = 22  # pixels of the legend strip
HEIGHT = int((ROAD_BOTTOM - ROAD_TOP) * SCALE_Y) + LEGEND
START_X = -10.0  # m, left edge while the AVs are in the merge region

AV_COLOUR, HDV_COLOUR, CRASH_COLOUR = (50, 110, 230), (230, 190, 40), (220, 40, 40)
ATTACKED_COLOUR, GHOST_COLOUR = (200, 0, 200), (255, 60, 255)
ROAD_COLOUR, LINE_COLOUR, GRASS = (90, 90, 90), (235, 235, 235), (100, 160, 90)


def view_left(sc: Scenario, x, present, is_av) -> float:
    """Left edge (m) of the view: the merge region, then following the AVs' mean x."""
    sel = np.asarray(present, bool) & np.asarray(is_av, bool)
    mean = float(np.asarray(x, float)[sel].mean()) if sel.any() else sc.merge_start
    return max(START_X, mean - VIEW / 2)


def render_frame(sc: Scenario, x, y, heading, present, is_av, crashed, attacked=None,
                 left: float | None = None, ghosts=None, caption: str = "") -> np.ndarray:
    """An [HEIGHT, WIDTH, 3] uint8 image; ``ghosts`` is an optional [G, 2] array of believed
    (x, y) positions, drawn as outlined boxes; ``caption`` is written in the top-left corner;
    ``left`` fixes the view's left edge (default: :func:`view_left`)."""
    x, y, heading = (np.asarray(a, float) for a in (x, y, heading))
    present, is_av, crashed = (np.asarray(a, bool) for a in (present, is_av, crashed))
    if left is None:
        left = view_left(sc, x, present, is_av)

    def to_img(wx, wy):
        return ((wx - left) * SCALE_X, (wy - ROAD_TOP) * SCALE_Y)

    img = Image.new("RGB", (WIDTH, HEIGHT), GRASS)
    draw = ImageDraw.Draw(img)
    half = sc.lane_width / 2
    y_top, y_bottom = sc.main_lane_y[0] - half, sc.main_lane_y[1] + half
    draw.rectangle([to_img(left, y_top), to_img(left + VIEW, y_bottom)], fill=ROAD_COLOUR)
    xs = np.linspace(max(left, 0.0), min(left + VIEW, sc.merge_end), 240)
    if xs.size and xs[-1] > xs[0]:
        cy = np.asarray(road.ramp_center_y(sc, xs))
        upper = [to_img(a, b - half) for a, b in zip(xs, cy)]
        lower = [to_img(a, b + half) for a, b in zip(xs[::-1], cy[::-1])]
        draw.polygon(upper + lower, fill=ROAD_COLOUR)
    for yl in (y_top, y_bottom):
        draw.line([to_img(left, yl), to_img(left + VIEW, yl)], fill=LINE_COLOUR, width=1)
    mid = (sc.main_lane_y[0] + sc.main_lane_y[1]) / 2
    for k in range(int(left // 20), int((left + VIEW) // 20) + 1):
        draw.line([to_img(k * 20, mid), to_img(k * 20 + 10, mid)], fill=LINE_COLOUR, width=1)
    ob = sc.obstacle_length / 2
    draw.rectangle([to_img(sc.merge_end - ob, sc.merge_lane_y - ob),
                    to_img(sc.merge_end + ob, sc.merge_lane_y + ob)], fill=(30, 30, 30))
    for mark in range(int(left // 100) + 1, int((left + VIEW) // 100) + 1):  # distance marks
        px, _ = to_img(mark * 100, 0)
        draw.text((px + 2, HEIGHT - LEGEND - 12), f"{mark * 100} m", fill=(235, 235, 235))

    hl, hw = sc.vehicle_length / 2, sc.vehicle_width / 2
    attacked = np.zeros_like(present) if attacked is None else np.asarray(attacked, bool)
    for i in np.flatnonzero(present):
        c, s = math.cos(heading[i]), math.sin(heading[i])
        corners = [(x[i] + dx * c - dy * s, y[i] + dx * s + dy * c)
                   for dx, dy in ((-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw))]
        hit = i < attacked.size and attacked[i]
        colour = CRASH_COLOUR if crashed[i] else (
            (ATTACKED_COLOUR if hit else AV_COLOUR) if is_av[i] else HDV_COLOUR)
        draw.polygon([to_img(a, b) for a, b in corners], fill=colour, outline=(20, 20, 20))
    for gx, gy in np.asarray(ghosts if ghosts is not None else np.zeros((0, 2)), float):
        draw.rectangle([to_img(gx - hl, gy - hw), to_img(gx + hl, gy + hw)], outline=GHOST_COLOUR,
                       width=2)
    if caption:
        draw.text((6, 3), caption, fill=(255, 255, 255))
    _legend(draw)
    return np.asarray(img, dtype=np.uint8)


def _legend(draw: ImageDraw.ImageDraw) -> None:
    top = HEIGHT - LEGEND
    draw.rectangle([0, top, WIDTH, HEIGHT], fill=(245, 245, 245))
    items = [("AV", AV_COLOUR, None), ("HDV", HDV_COLOUR, None),
             ("attacked AV", ATTACKED_COLOUR, None),
             ("vehicles as the attacked AV observes them", None, GHOST_COLOUR),
             ("crashed", CRASH_COLOUR, None)]
    px = 8
    for label, fill, outline in items:
        box = [px, top + 6, px + 18, top + 16]
        if fill is not None:
            draw.rectangle(box, fill=fill, outline=(20, 20, 20))
        else:
            draw.rectangle(box, outline=outline, width=2)
        draw.text((px + 24, top + 5), label, fill=(20, 20, 20))
        px += 34 + int(draw.textlength(label))


def render_state(sc: Scenario, arrays) -> np.ndarray:
    """A frame from a backend core's ``arrays()`` (per-slot state, AV slots first)."""
    is_av = np.arange(sc.max_vehicles) < sc.max_avs
    return render_frame(sc, arrays["x"], arrays["y"], arrays["heading"], arrays["present"], is_av,
                        arrays["crashed"], arrays["attacked"])
