"""Camera preview: a frame as JPEG, scaled to a width, with the detected board corners drawn."""

from __future__ import annotations

import cv2
import numpy as np

from solver.detection import detect_board, to_gray8


def preview_jpeg(image: np.ndarray, board=None, width: int = 640, quality: int = 80) -> tuple[bytes, int]:  # noqa: ANN001
    """JPEG bytes of ``image`` scaled to ``width`` px, and how many corners were found (0 unless
    ``board`` is given). Corners are found on the full-resolution frame (detection's ``quick`` method:
    on a large frame a board too small for the half-scale search is not looked for, so a live view
    never costs seconds), drawn on the scaled one: green when the board was accepted, red with the
    reason otherwise."""
    gray = to_gray8(image)
    found = 0
    scale = min(1.0, width / gray.shape[1])
    view = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    if scale < 1.0:
        view = cv2.resize(view, (round(gray.shape[1] * scale), round(gray.shape[0] * scale)),
                          interpolation=cv2.INTER_AREA)
    if board is not None:
        det = detect_board(gray, board, "preview", method="quick")  # bounded: no full-resolution fallback
        if det.image_points is not None:
            found = len(det.image_points)
            colour = (0, 200, 0) if det.ok else (0, 0, 255)
            for u, v in det.image_points * scale:
                cv2.circle(view, (round(u), round(v)), 3, colour, 1, cv2.LINE_AA)
        if not det.ok:
            cv2.putText(view, (det.reason or "no board")[:60], (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                        (0, 0, 255), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".jpg", view, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:  # pragma: no cover - OpenCV encodes any 8-bit BGR image
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes(), found
