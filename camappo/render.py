"""Top-down RGB frames of the merge scenario, from plain per-vehicle arrays (any backend).

Lanes grey with white lines, the ramp and its obstacle, AVs blue, HDVs yellow, crashed vehicles
red, the attacked AV outlined in magenta and, optionally, where its noisy observation puts the
vehicles it sees ("ghosts", magenta outlines). The view follows the AVs' mean x.
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw

from camappo.scenario import Scenario
from camappo.sim import road

WIDTH, HEIGHT = 600, 150  # pixels
SCALE = 5.0  # pixels per metre
VIEW = WIDTH / SCALE  # m of road shown

AV_COLOUR, HDV_COLOUR, CRASH_COLOUR = (50, 110, 230), (230, 190, 40), (220, 40, 40)
ROAD_COLOUR, LINE_COLOUR, GRASS = (90, 90, 90), (235, 235, 235), (100, 160, 90)


GHOST_COLOUR = (230, 0, 230)


def render_frame(sc: Scenario, x, y, heading, present, is_av, crashed, attacked=None,
                 centre_x: float | None = None, ghosts=None, caption: str = "") -> np.ndarray:
    """An [HEIGHT, WIDTH, 3] uint8 image; ``ghosts`` is an optional [G, 2] array of believed
    (x, y) positions, drawn as outlined boxes; ``caption`` is written in the top-left corner."""
    x, y, heading = (np.asarray(a, float) for a in (x, y, heading))
    present, is_av, crashed = (np.asarray(a, bool) for a in (present, is_av, crashed))
    if centre_x is None:
        sel = present & is_av
        centre_x = float(x[sel].mean()) if sel.any() else sc.merge_start
    left = centre_x - VIEW / 2
    top = sc.main_lane_y[0] - sc.lane_width  # world y at the image's top edge (y grows down)

    def to_img(wx, wy):
        return ((wx - left) * SCALE, (wy - top) * SCALE)

    img = Image.new("RGB", (WIDTH, HEIGHT), GRASS)
    draw = ImageDraw.Draw(img)
    half = sc.lane_width / 2
    y_top, y_bottom = sc.main_lane_y[0] - half, sc.main_lane_y[1] + half
    draw.rectangle([to_img(left, y_top), to_img(left + VIEW, y_bottom)], fill=ROAD_COLOUR)
    xs = np.linspace(max(left, 0.0), min(left + VIEW, sc.merge_end), 120)
    if xs.size and xs[-1] > xs[0]:
        cy = np.asarray(road.ramp_center_y(sc, xs))
        upper = [to_img(a, b - half) for a, b in zip(xs, cy)]
        lower = [to_img(a, b + half) for a, b in zip(xs[::-1], cy[::-1])]
        draw.polygon(upper + lower, fill=ROAD_COLOUR)
    for yl in (y_top, y_bottom):
        draw.line([to_img(left, yl), to_img(left + VIEW, yl)], fill=LINE_COLOUR, width=1)
    mid = (sc.main_lane_y[0] + sc.main_lane_y[1]) / 2
    for k in range(int(left // 10), int((left + VIEW) // 10) + 1):
        draw.line([to_img(k * 10, mid), to_img(k * 10 + 5, mid)], fill=LINE_COLOUR, width=1)
    ob = sc.obstacle_length / 2
    draw.rectangle([to_img(sc.merge_end - ob, sc.merge_lane_y - ob),
                    to_img(sc.merge_end + ob, sc.merge_lane_y + ob)], fill=(30, 30, 30))

    hl, hw = sc.vehicle_length / 2, sc.vehicle_width / 2
    attacked = np.zeros_like(present) if attacked is None else np.asarray(attacked, bool)
    for i in np.flatnonzero(present):
        c, s = math.cos(heading[i]), math.sin(heading[i])
        corners = [(x[i] + dx * c - dy * s, y[i] + dx * s + dy * c)
                   for dx, dy in ((-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw))]
        colour = CRASH_COLOUR if crashed[i] else (AV_COLOUR if is_av[i] else HDV_COLOUR)
        outline = (230, 0, 230) if i < attacked.size and attacked[i] else (20, 20, 20)
        draw.polygon([to_img(a, b) for a, b in corners], fill=colour, outline=outline)
    for gx, gy in np.asarray(ghosts if ghosts is not None else np.zeros((0, 2)), float):
        draw.rectangle([to_img(gx - hl, gy - hw), to_img(gx + hl, gy + hw)], outline=GHOST_COLOUR)
    if caption:
        draw.text((4, 2), caption, fill=(255, 255, 255))
    return np.asarray(img, dtype=np.uint8)


def render_state(sc: Scenario, arrays) -> np.ndarray:
    """A frame from a backend core's ``arrays()`` (per-slot state, AV slots first)."""
    is_av = np.arange(sc.max_vehicles) < sc.max_avs
    return render_frame(sc, arrays["x"], arrays["y"], arrays["heading"], arrays["present"], is_av,
                        arrays["crashed"], arrays["attacked"])
