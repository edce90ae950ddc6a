"""Draw TTF's per-patch decisions over frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

# Recomputed because the pixels changed / because attention ranks the patch in the top-k / both.
PIXEL_COLOR = np.array([255, 60, 60])
ATTENTION_COLOR = np.array([60, 120, 255])
BOTH_COLOR = np.array([220, 60, 255])


def overlay_masks(
    frame: np.ndarray,
    recompute: np.ndarray,
    pixel_changed: np.ndarray | None = None,
    attention_topk: np.ndarray | None = None,
    is_keyframe: bool = False,
) -> np.ndarray:
    """frame: HxWx3 uint8; masks: [N] bool over a square patch grid. Reused patches are dimmed;
    recomputed ones are tinted by the reason (red: pixels changed, blue: attention, magenta: both)."""
    height, width = frame.shape[:2]
    grid = int(round(np.sqrt(recompute.size)))
    if grid * grid != recompute.size:
        raise ValueError(f"mask of {recompute.size} patches is not a square grid")

    def upsample(mask: np.ndarray) -> np.ndarray:
        cells = mask.reshape(grid, grid).astype(np.uint8)
        return np.asarray(Image.fromarray(cells * 255).resize((width, height), Image.Resampling.NEAREST)) > 0

    out = frame.astype(np.float32)
    reused = ~upsample(recompute)
    out[reused] *= 0.35
    if not is_keyframe:
        pix = upsample(pixel_changed) if pixel_changed is not None else np.zeros((height, width), bool)
        att = upsample(attention_topk) if attention_topk is not None else np.zeros((height, width), bool)
        for region, color in ((pix & ~att, PIXEL_COLOR), (att & ~pix, ATTENTION_COLOR), (pix & att, BOTH_COLOR)):
            out[region] = 0.55 * out[region] + 0.45 * color
    return out.clip(0, 255).astype(np.uint8)


def mask_grid(rows: list[tuple[str, list[np.ndarray]]], captions: list[str], tile: int = 112) -> Image.Image:
    """A labelled grid: one row per (label, tiles), one column per caption."""
    label_width, caption_height = 70, 16
    columns = max(len(tiles) for _, tiles in rows)
    canvas = Image.new("RGB", (label_width + columns * tile, caption_height + len(rows) * tile), "white")
    draw = ImageDraw.Draw(canvas)
    for c, caption in enumerate(captions):
        draw.text((label_width + c * tile + 4, 2), caption, fill="black")
    for r, (label, tiles) in enumerate(rows):
        top = caption_height + r * tile
        draw.text((4, top + tile // 2 - 6), label, fill="black")
        for c, image in enumerate(tiles):
            canvas.paste(Image.fromarray(image).resize((tile, tile), Image.Resampling.BILINEAR), (label_width + c * tile, top))
    return canvas


def save_png(image: Image.Image, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    image.save(path)
    return path
