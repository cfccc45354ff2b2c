"""The text drawn over each video frame: what was asked, what ran, and what the Gate said.

:func:`overlay_lines` is pure (tested without any rendering); :func:`draw_overlay` paints
the lines on a band at the top of an RGB frame with Pillow.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional

import numpy as np

from ..decision import Decision

GREEN, RED, AMBER = (60, 210, 90), (255, 80, 70), (255, 180, 40)


@dataclass(frozen=True)
class OverlayText:
    """Lines to draw and the colour of the verdict (RGB)."""

    lines: List[str]
    colour: tuple


def _score(decision: Decision, stage: str, label: str) -> str:
    result = decision.stages.get(stage)
    if result is None:
        return f"{label} not reached"
    if result.score is None:
        return f"{label} {result.status}"
    if result.threshold is None:
        return f"{label} {result.score:.4g}"
    op = ">" if result.score > result.threshold else "<="
    return f"{label} {result.score:.4g} {op} {result.threshold:.4g}"


def overlay_lines(t: float, decision: Optional[Decision], *, held: bool = False,
                  rejection: Optional[Decision] = None, fallback_prompt: str = "stand") -> OverlayText:
    """The overlay of one frame.

    Args:
        t: session time, s.
        decision: the Gate decision whose segment is playing (None before the first one).
        held: the frame comes from the deadline-miss hold, not from the Gate.
        rejection: the last rejected decision while the Gate waits for a new command
            (its stage and scores stay on screen while the fallback command runs).
        fallback_prompt: the Gate's fallback command (``gate.fallback.prompt``).
    """
    if decision is None:
        return OverlayText([f"t {t:5.2f} s", "waiting for the first approved segment"], AMBER)
    lines = [f"t {t:5.2f} s  prompt: {decision.prompt!r}"]
    if held:
        lines.append("ran: HOLD (deadline miss: buffer empty, braking)")
        colour = AMBER
    elif decision.accepted:
        ran = f"ran: {decision.command!r}"
        if decision.command != decision.prompt:
            ran += "  (fallback; waiting for a new command)"
        lines.append(ran)
        colour = GREEN if rejection is None else AMBER
    else:
        lines.append("ran: hold the last safe frame" if decision.held
                     else f"ran: fallback {fallback_prompt!r} (to the nominal pose)")
        colour = RED
    shown = decision if not decision.accepted else rejection
    if shown is not None:
        lines.append(f"Gate: REJECTED by {shown.stage} stage")
    else:
        lines.append("Gate: ACCEPTED (all 3 stages)")
    scored = shown if shown is not None else decision
    lines.append(f"{_score(scored, 'semantic', 'd2')}   {_score(scored, 'instability', 'R')}")
    return OverlayText(lines, colour)


def draw_overlay(frame: np.ndarray, text: OverlayText, font_px: int = 10) -> np.ndarray:
    """``frame`` (H, W, 3) uint8 with ``text`` on a dark band at the top; returns a new array."""
    from PIL import Image, ImageDraw, ImageFont

    img = Image.fromarray(np.ascontiguousarray(frame))
    draw = ImageDraw.Draw(img, "RGBA")
    try:
        font = ImageFont.load_default(size=font_px)
    except TypeError:  # Pillow < 10.1 has one fixed-size bitmap font
        font = ImageFont.load_default()
    line_h = font_px + 2
    band = 4 + line_h * len(text.lines)
    draw.rectangle([0, 0, img.width, band], fill=(0, 0, 0, 190))
    draw.rectangle([0, 0, 3, band], fill=text.colour + (255,))
    for i, line in enumerate(text.lines):
        fill = text.colour if i == 2 else (235, 235, 235)
        draw.text((7, 2 + i * line_h), line, fill=fill, font=font)
    return np.asarray(img)
