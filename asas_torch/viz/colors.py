"""The terrain colours used by every overlay (the thesis's figure 3-22 and GUI:
sand red/orange, bedrock blue, gravel green, unknown black)."""

from __future__ import annotations

#: RGB, 0..255. Classes an expert adds at run time get colours from EXTRA.
CLASS_COLORS: dict[str, tuple[int, int, int]] = {
    "sand": (240, 110, 30),
    "bedrock": (40, 90, 230),
    "gravel": (30, 180, 60),
    "soil": (170, 120, 60),
    "big_rock": (150, 40, 160),
    "unknown": (0, 0, 0),
}
EXTRA_COLORS: list[tuple[int, int, int]] = [(110, 70, 20), (0, 200, 200), (200, 60, 120), (120, 120, 120)]

#: Risk levels (low / medium / high, and no data). They share no colour with
#: the terrain palette (SPEC fixes gravel green, so "low" is not green): the
#: report shows both side by side, and each must read at a glance.
#: tests/test_viz_overlay.py checks every risk colour is far from every
#: terrain colour.
RISK_COLORS: dict[str, tuple[int, int, int]] = {
    "low": (235, 235, 235),
    "medium": (250, 215, 0),
    "high": (255, 0, 0),
    "no data": (90, 90, 90),
}


def class_color(name: str, index: int = 0) -> tuple[int, int, int]:
    """The RGB colour of class ``name`` (a stable extra colour if unnamed)."""
    if name in CLASS_COLORS:
        return CLASS_COLORS[name]
    return EXTRA_COLORS[index % len(EXTRA_COLORS)]
