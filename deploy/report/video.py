"""Evaluation videos: browser-playable H.264 MP4 (imageio-ffmpeg's own ffmpeg, libx264, yuv420p).

Each frame: [third-person view | every seeker's front camera | every observer's top view] (one of each: UAV 1
and UAV 2; a team too wide for one row of MAX_VIEWS_WIDTH pixels takes several) above an info strip with the
step, distance, return and outcome, and each agent's message of this step as a small bar chart
(one bar per component, up for positive, down for negative, full height at +-1).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

PANEL_HEIGHT = 240
STRIP_HEIGHT = 112
BAR_WIDTH = 12
BAR_GAP = 4
BAR_HALF_HEIGHT = 30
POSITIVE = (60, 200, 255)   # RGB of a positive message component
NEGATIVE = (255, 140, 40)   # RGB of a negative one
TEXT = (255, 255, 255)
MAX_VIEWS_WIDTH = 1920
"""Views wider than this in one row wrap onto the next row (teams of many agents)."""


def _fit(image: np.ndarray, height: int) -> np.ndarray:
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    width = max(1, round(image.shape[1] * height / image.shape[0]))
    return cv2.resize(np.ascontiguousarray(image), (width, height), interpolation=cv2.INTER_NEAREST)


def env_views(env: Any) -> list[tuple[str, np.ndarray]]:
    """(title, RGB or grey view) of the env's current state: the urban task's third-person view, every seeker's
    front camera and every observer's top camera, titled by agent; else env.render()."""
    cameras = getattr(env, "cameras", None)
    config = getattr(env, "config", None)
    if cameras is not None and hasattr(cameras, "third_person") and hasattr(config, "seeker_names"):
        return ([("third person", cameras.third_person())]
                + [(f"{a} front camera", cameras.front_gray(i)) for i, a in enumerate(config.seeker_names)]
                + [(f"{a} top camera", cameras.top_rgb(j)) for j, a in enumerate(config.observer_names)])
    frame = env.render() if hasattr(env, "render") else None
    if isinstance(frame, np.ndarray) and frame.ndim == 3:
        return [("", frame)]
    blank = np.zeros((PANEL_HEIGHT, PANEL_HEIGHT, 3), np.uint8)
    cv2.putText(blank, "no view", (10, PANEL_HEIGHT // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.6, TEXT, 1, cv2.LINE_AA)
    return [("", blank)]


def _rows(fitted: Sequence[np.ndarray]) -> np.ndarray:
    """The fitted views side by side, wrapping onto a new row where one would pass ``MAX_VIEWS_WIDTH``."""
    rows: list[list[np.ndarray]] = [[]]
    for image in fitted:
        if rows[-1] and sum(v.shape[1] for v in rows[-1]) + image.shape[1] > MAX_VIEWS_WIDTH:
            rows.append([])
        rows[-1].append(image)
    width = max(sum(v.shape[1] for v in row) for row in rows)
    out = np.zeros((PANEL_HEIGHT * len(rows), width, 3), np.uint8)
    for r, row in enumerate(rows):
        line = np.hstack(row)
        out[r * PANEL_HEIGHT:(r + 1) * PANEL_HEIGHT, : line.shape[1]] = line
    return out


def bar_origin(frame_width: int, agent_index: int, n_components: Sequence[int],
               views_height: int = PANEL_HEIGHT) -> tuple[int, int]:
    """(x, baseline y) in a composed frame of the first bar of agent ``agent_index``'s chart (``views_height``:
    the height of the views above the strip, one row of them by default)."""
    x = 8
    for j in range(agent_index):
        x += _chart_width(n_components[j]) + 24
    return x, views_height + STRIP_HEIGHT - BAR_HALF_HEIGHT - 8


def _chart_width(n: int) -> int:
    return max(n * (BAR_WIDTH + BAR_GAP) - BAR_GAP, 60)


def compose(panels: Sequence[np.ndarray], caption: str, messages: Sequence[tuple[str, np.ndarray]],
            titles: Sequence[str] = ()) -> np.ndarray:
    """One RGB frame (height and width multiples of 16): views side by side, caption and message bars."""
    fitted = [_fit(p, PANEL_HEIGHT) for p in panels]
    for image, title in zip(fitted, titles, strict=False):
        cv2.putText(image, title, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 0), 1, cv2.LINE_AA)
    views = _rows(fitted)
    views_height = views.shape[0]
    charts = [(name, np.asarray(m, np.float32).reshape(-1)) for name, m in messages]
    sizes = [m.size for _, m in charts]
    need = 8 + sum(_chart_width(n) + 24 for n in sizes)
    width = max(views.shape[1], need, 320)
    width += (-width) % 16
    height = views_height + STRIP_HEIGHT
    height += (-height) % 16
    frame = np.zeros((height, width, 3), np.uint8)
    frame[:views_height, : views.shape[1]] = views
    cv2.putText(frame, caption, (8, views_height + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, TEXT, 1, cv2.LINE_AA)
    for i, (name, m) in enumerate(charts):
        x0, base = bar_origin(width, i, sizes, views_height)
        cv2.putText(frame, f"{name} says", (x0, base - BAR_HALF_HEIGHT - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    TEXT, 1, cv2.LINE_AA)
        cv2.line(frame, (x0, base), (x0 + _chart_width(m.size), base), (120, 120, 120), 1)
        for k, v in enumerate(np.clip(m, -1.0, 1.0)):
            h = int(round(abs(float(v)) * BAR_HALF_HEIGHT))
            if h == 0:
                continue
            x = x0 + k * (BAR_WIDTH + BAR_GAP)
            top, bottom = (base - h, base) if v > 0 else (base + 1, base + h)
            frame[top:bottom, x: x + BAR_WIDTH] = POSITIVE if v > 0 else NEGATIVE
    return frame


class H264Writer:
    """Frames (RGB uint8, all the same size) -> an H.264 MP4 that browsers play."""

    def __init__(self, path: str | Path, fps: float = 10.0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps = fps
        self._gen: Any = None
        self._size: tuple[int, int] | None = None
        self.frames = 0

    def write(self, frame: np.ndarray) -> None:
        import imageio_ffmpeg

        frame = np.ascontiguousarray(frame, dtype=np.uint8)
        size = (frame.shape[1], frame.shape[0])
        if self._gen is None:
            self._size = size
            self._gen = imageio_ffmpeg.write_frames(
                str(self.path), size, fps=self.fps, codec="libx264", pix_fmt_in="rgb24", pix_fmt_out="yuv420p",
                quality=None, bitrate=None, macro_block_size=16,
                output_params=["-crf", "20", "-preset", "veryfast", "-movflags", "+faststart"],
                ffmpeg_log_level="error")
            self._gen.send(None)
        elif size != self._size:
            raise ValueError(f"frame size {size} differs from the video's {self._size}")
        self._gen.send(frame)
        self.frames += 1

    def close(self) -> None:
        if self._gen is not None:
            self._gen.close()
            self._gen = None

    def __enter__(self) -> H264Writer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_frames(path: str | Path) -> list[np.ndarray]:
    """Decode a video back to RGB frames (tests, thumbnails)."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path), pix_fmt="rgb24")
    meta = next(reader)
    w, h = meta["size"]
    return [np.frombuffer(b, np.uint8).reshape(h, w, 3) for b in reader]


class EpisodeFilm:
    """An evaluation observer (deploy.report.evaluation.Observer) that films one episode."""

    def __init__(self, path: str | Path, names: Sequence[str], message_dims: Sequence[int], mode: str,
                 fps: float = 10.0) -> None:
        self.writer = H264Writer(path, fps)
        self.speakers = [(n, i) for i, (n, d) in enumerate(zip(names, message_dims, strict=True)) if d > 0]
        self.mode = mode

    def __call__(self, env: Any, record: Any) -> None:
        info = record.info or {}
        parts = [f"step {record.step}"]
        if info.get("distance") is not None:
            parts.append(f"d={float(info['distance']):.1f} m")
        parts.append(f"return={record.return_:.1f}")
        parts.append(f"messages {self.mode}")
        if record.done:
            outcome = info.get("reason") or ("success" if info.get("success") else "end")
            if info.get("collision"):
                outcome += f" ({info['collision']})"
            parts.append(outcome)
        views = env_views(env)
        frame = compose([view for _, view in views], "  ".join(parts),
                        [(n, record.messages[i]) for n, i in self.speakers], [title for title, _ in views])
        self.writer.write(frame)

    def close(self) -> None:
        self.writer.close()
