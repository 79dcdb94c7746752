"""A 2D drawing of the robot from its observation, as an RGB array (headless, numpy only).

The camera follows the body: the ground is the bottom band, the body beam is drawn at its
height and pitch, each leg from the hip along its world angle to the foot, with the series
spring coloured by its compression and a contact-force arrow when the foot is down.
"""

from __future__ import annotations

import numpy as np


def check_render_mode(render_mode: str | None) -> None:
    """Refuses a ``render_mode`` other than ``None`` or ``"rgb_array"`` (the only frames
    Stance draws) with a ``ValueError``."""
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")


WIDTH, HEIGHT = 400, 300
PIXELS_PER_METRE = 300.0
GROUND_ROW = 270
FOOT_OFFSET = 0.5  # m, hip joint to foot at zero extension (SPEC §1.1)
BODY_HALF_WIDTH = 0.25  # m, drawn
_SKY = np.array([236, 242, 248], dtype=np.uint8)
_GROUND = np.array([120, 100, 80], dtype=np.uint8)


def _draw_line(
    image: np.ndarray,
    start: tuple[float, float],
    end: tuple[float, float],
    colour: tuple[int, int, int],
    width: int = 3,
) -> None:
    """Draws a thick segment between two (x, y) points in metres, camera at x = 0."""
    (x0, y0), (x1, y1) = start, end
    steps = int(max(abs(x1 - x0), abs(y1 - y0)) * PIXELS_PER_METRE) + 2
    xs = np.linspace(x0, x1, steps) * PIXELS_PER_METRE + WIDTH / 2
    ys = GROUND_ROW - np.linspace(y0, y1, steps) * PIXELS_PER_METRE
    half = width // 2
    for dx in range(-half, half + 1):
        for dy in range(-half, half + 1):
            cols = np.clip(np.round(xs + dx).astype(int), 0, WIDTH - 1)
            rows = np.clip(np.round(ys + dy).astype(int), 0, HEIGHT - 1)
            image[rows, cols] = colour


def draw(observation: np.ndarray, names: list[str]) -> np.ndarray:
    """The frame for one observation (``names``: the observation's entry names)."""
    index = {name: i for i, name in enumerate(names)}
    image = np.empty((HEIGHT, WIDTH, 3), dtype=np.uint8)
    image[:] = _SKY
    image[GROUND_ROW:] = _GROUND
    height = float(observation[index["body_height"]])
    pitch = float(observation[index["body_pitch"]])
    direction = np.array([np.cos(pitch), np.sin(pitch)])
    hip = np.array([0.0, height])
    left, right = hip - BODY_HALF_WIDTH * direction, hip + BODY_HALF_WIDTH * direction
    _draw_line(image, tuple(left), tuple(right), (40, 60, 140), width=7)
    legs = sum(1 for n in names if n.endswith("_angle") and n.startswith("hip"))
    for k in range(legs):
        angle = pitch + float(observation[index[f"hip{k}_angle"]])
        extension = float(observation[index[f"leg{k}_extension"]])
        compression = float(observation[index[f"nut{k}_position"]]) - extension
        down = np.array([np.sin(angle), -np.cos(angle)])
        foot = hip + (FOOT_OFFSET + extension) * down
        spring_top = hip + 0.25 * down
        shade = int(np.clip(abs(compression) / 0.03, 0.0, 1.0) * 255)
        _draw_line(image, tuple(hip), tuple(spring_top), (90, 90, 90), width=5)
        _draw_line(image, tuple(spring_top), tuple(foot), (shade, 40, 255 - shade), width=3)
        if observation[index[f"foot{k}_contact"]] > 0.5:
            arrow = min(abs(compression) * 8.0, 0.25) + 0.05
            tip = foot + np.array([0.0, arrow])
            _draw_line(image, tuple(foot), tuple(tip), (220, 40, 40), width=3)
    _draw_line(image, (0.0, height), (0.0, height), (250, 200, 0), width=9)
    return image
