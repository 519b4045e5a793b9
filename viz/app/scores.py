"""The inspector's Scores tab: the three initial score maps and the final one, and a clicked patch's list.

Each map is one picture: a block per image scale (columns: that scale's tokens, rows: point nodes), every
block the same width so that the coarsest scale's few tokens are as readable as the finest's many, with
a node axis on the left, each block's scale and token count under it and a colour bar of the cosine
similarity on the right (one range per map, shared by its blocks).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from viz.app.state import PatchMatches
from viz.trace import colors

if TYPE_CHECKING:
    import viser

    from viz.app.scene import TraceGeometry
    from viz.trace.trace import Trace

SCORE_BLOCK = 140  # px width of one scale's block, whatever its token count
SCORE_HEIGHT = 160  # px height of the blocks (rows: point nodes)
SCORE_LEFT = 34  # px left margin: the node axis
SCORE_GAP = 6  # px between blocks
SCORE_BOTTOM = 16  # px under the blocks: each block's scale and token count
SCORE_BAR = 56  # px right of the blocks: the colour bar and its labels
_BACKGROUND = (245, 245, 245)
_TEXT = (30, 30, 30)
_MARK = (255, 220, 0)
_BLANK = np.full((8, 8, 3), 255, dtype=np.uint8)
CLICK_TEXT = "Click an image patch (on the image plane or a frustum)."


class ScorePanel:
    """The three initial score maps and the final one (rows: point nodes, columns: image tokens)."""

    def __init__(self, gui: viser.GuiApi) -> None:
        gui.add_markdown(
            "Cosine similarity of every image token (columns, one block per scale 0 | 1 | 2) with every "
            "point node (rows): f_p1, f_p2, f_p3 and their element-wise max, the final map; the colour bar "
            "gives each map's range. A clicked patch is marked in yellow."
        )
        self.maps = [gui.add_image(_BLANK, label=f"initial score map {k + 1}") for k in range(3)]
        self.maps.append(gui.add_image(_BLANK, label="final score map"))
        self.selection = gui.add_markdown(CLICK_TEXT)
        self._images: list[np.ndarray] = []
        self._geometry: TraceGeometry | None = None

    def show(self, geometry: TraceGeometry) -> None:
        uhmm, layout = geometry.trace.output.uhmm, geometry.trace.layout
        maps = [*uhmm.initial_scores, uhmm.scores]
        self._images = [score_map_image(m, layout.offsets) for m in maps]
        self._geometry = geometry
        for k, handle in enumerate(self.maps):
            handle.visible = k < len(maps)
            if k < len(maps):
                handle.image = self._images[k]

    def select(self, matches: PatchMatches | None, name: str) -> None:
        geometry = self._geometry
        if geometry is None:
            return
        if matches is None:
            for handle, image in zip(self.maps, self._images, strict=False):
                handle.image = image
            self.selection.content = CLICK_TEXT
            return
        column = token_column(matches.token, geometry.trace.layout.offsets)
        for handle, image in zip(self.maps, self._images, strict=False):
            marked = image.copy()
            marked[:SCORE_HEIGHT, max(column - 1, 0) : column + 2] = _MARK
            handle.image = marked
        self.selection.content = patch_markdown(geometry.trace, matches, name)


def token_column(token: int, offsets: tuple[int, ...]) -> int:
    """The x (px) of image ``token``'s column in :func:`score_map_image`'s picture."""
    scale = int(np.searchsorted(offsets, token, side="right")) - 1
    count = offsets[scale + 1] - offsets[scale]
    left = SCORE_LEFT + scale * (SCORE_BLOCK + SCORE_GAP)
    return left + int((token - offsets[scale] + 0.5) / count * SCORE_BLOCK)


def score_map_image(scores: np.ndarray, offsets: tuple[int, ...]) -> np.ndarray:
    """(h, w, 3) uint8 picture of a (T, M) score map: a block per scale, axes and a colour bar."""
    matrix = np.asarray(scores, dtype=np.float64).T  # (M, T)
    if matrix.size == 0:
        return _BLANK
    finite = matrix[np.isfinite(matrix)]
    low, high = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    scales = len(offsets) - 1
    width = SCORE_LEFT + scales * SCORE_BLOCK + (scales - 1) * SCORE_GAP + SCORE_BAR
    image = np.full((SCORE_HEIGHT + SCORE_BOTTOM, width, 3), _BACKGROUND, dtype=np.uint8)
    rgb = colors.similarity_colors(colors.normalize(matrix, low, high))
    for s in range(scales):
        block = rgb[:, offsets[s] : offsets[s + 1]]
        # Few tokens (or nodes) are drawn as blocks, many are averaged down.
        shrink = block.shape[1] > SCORE_BLOCK or block.shape[0] > SCORE_HEIGHT
        block = cv2.resize(
            block, (SCORE_BLOCK, SCORE_HEIGHT), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_NEAREST
        )
        left = SCORE_LEFT + s * (SCORE_BLOCK + SCORE_GAP)
        image[:SCORE_HEIGHT, left : left + SCORE_BLOCK] = block
        _text(image, f"scale {s}: {offsets[s + 1] - offsets[s]} tokens", (left + 2, SCORE_HEIGHT + 12))
    nodes = matrix.shape[0]
    _text(image, "0", (SCORE_LEFT - 10, 10))
    _text(image, "node", (2, SCORE_HEIGHT // 2 + 4))
    _text(image, str(nodes - 1), (2, SCORE_HEIGHT - 3))
    bar_left = width - SCORE_BAR + 8
    ramp = colors.similarity_colors(np.linspace(1.0, 0.0, SCORE_HEIGHT))[:, None]  # high on top
    image[:SCORE_HEIGHT, bar_left : bar_left + 10] = np.repeat(ramp, 10, axis=1)
    _text(image, f"{high:.2f}", (bar_left + 13, 10))
    _text(image, "cos", (bar_left + 13, SCORE_HEIGHT // 2 + 4))
    _text(image, f"{low:.2f}", (bar_left + 13, SCORE_HEIGHT - 3))
    return image


def _text(image: np.ndarray, text: str, origin: tuple[int, int]) -> None:
    cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.33, _TEXT, 1, cv2.LINE_AA)


def patch_markdown(trace: Trace, matches: PatchMatches, name: str) -> str:
    """What a clicked patch matches, as markdown; with ground truth, which of its best point patches
    overlap it (a ground-truth patch pair, the PIR's criterion)."""
    layout = trace.layout
    s = matches.scale
    local = matches.token - layout.offsets[s]
    cols = layout.grid_shapes[s][1]
    variance = trace.patch_variance(s)
    var_text = trace.level_variance_text(s) if variance is None else f"variance {variance.ravel()[local]:.4g}"
    truth = None if trace.truth is None else trace.truth.patch_pair(matches.token, matches.nodes)
    lines = [
        f"**{name}: patch {matches.token}** (scale {s}, row {local // cols}, column {local % cols}; "
        f"{var_text})",
        "",
        "| rank | node | score |" + (" ground-truth match |" if truth is not None else ""),
        "|---|---|---|" + ("---|" if truth is not None else ""),
    ]
    for i, (node, score) in enumerate(zip(matches.nodes, matches.scores, strict=True)):
        mark = "" if truth is None else f" {'yes' if truth[i] else 'no'} |"
        lines.append(f"| {i + 1} | {node} | {score:.3f} |{mark}")
    if trace.truth is None:
        judged = "correctness unknown: no ground truth"
    else:
        judged = f"{int(trace.truth.fine_correct[matches.fine].sum()) if len(matches.fine) else 0} correct"
    lines += [
        "",
        f"{len(matches.coarse)} coarse match(es), {len(matches.fine)} fine match(es) ({judged}).",
    ]
    return "\n".join(lines)


__all__ = ["SCORE_BLOCK", "SCORE_HEIGHT", "ScorePanel", "patch_markdown", "score_map_image", "token_column"]
