"""The human-proxy test's window (pygame, 1280x720, keyboard only): the masked replay on the
left, the participant's face on the right, the ranking and the key legend below.

The replay is semantically anonymised (thesis Fig. 4.3): each object type is a square in its
mask's colour with the mask's letter, the taxi a dark green circle, the road tinted with the
colour of the last pickup's mask. The face is the participant's video, the face dlib's
detector finds in it enlarged (the picture's centre where it finds none), when the store holds
one (with consent); otherwise a drawing of the tracked head pose and
action units of the frame the camera took at that moment (camera time = game time + clock
offset). Headless, the keys come from a script (``app.study.proxy.parse_script``) and the
replay's clock advances only on ``wait``.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pygame

from app.study.proxy import MASK_COLOURS, MASKS, Material
from reaction.schema import AU_R_COLUMNS
from robotaxi.game import save_png
from robotaxi.level import load_level

SIZE = (1280, 720)
BG = (24, 26, 32)
TEXT = (235, 235, 240)
DIM = (150, 152, 165)
WALL = (55, 57, 64)
ROAD = (120, 122, 128)
AGENT = (0, 100, 0)
SKIN = (225, 190, 160)
LEGEND = (
    "1/2/3 or A/B/C: add mask to ranking (best first)   Backspace: undo   Enter: confirm",
    "Space: pause/resume   Right: skip 5 s   Esc: stop (answers given are kept)",
)
KEYS = {
    pygame.K_1: "1",
    pygame.K_2: "2",
    pygame.K_3: "3",
    pygame.K_a: "a",
    pygame.K_b: "b",
    pygame.K_c: "c",
    pygame.K_BACKSPACE: "backspace",
    pygame.K_RETURN: "return",
    pygame.K_KP_ENTER: "return",
    pygame.K_SPACE: "space",
    pygame.K_RIGHT: "right",
    pygame.K_ESCAPE: "escape",
}
DETECT_EVERY = 10
"""Video frames between two face detections (a detection costs ~15-25 ms, docs/face.md)."""
FACE_MARGIN = 1.6
"""The shown square's side, in detected face boxes (the box is about brows to chin)."""
MASK_OF_KEY = {"1": "A", "2": "B", "3": "C", "a": "A", "b": "B", "c": "C"}
_AU = {name: i for i, name in enumerate(AU_R_COLUMNS)}


def _mix(a, b, w: float):
    return tuple(round(x * (1 - w) + y * w) for x, y in zip(a, b, strict=True))


class ProxyWindow:
    def __init__(self, headless: bool) -> None:
        self.headless = headless
        if headless:
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        pygame.display.init()
        pygame.font.init()
        self.screen = pygame.display.set_mode(SIZE)
        pygame.display.set_caption("empathic proxy")
        self.font = pygame.font.Font(None, 26)
        self.big = pygame.font.Font(None, 40)
        self._video: Any = None
        self._detector: Any = None  # a DlibBackend once needed; False where dlib is missing
        self._face_at: tuple[int, Any] | None = None  # (video frame index, detected box or None)

    def close(self) -> None:
        if self._video is not None:
            self._video.release()
        pygame.display.quit()

    # --- drawing ------------------------------------------------------------------------------

    def draw(
        self,
        m: Material,
        masks: dict[str, str],
        t: float,
        ranking: list[str],
        header: str,
        paused: bool,
    ) -> None:
        s = self.screen
        s.fill(BG)
        s.blit(self.font.render(header, True, TEXT), (20, 10))
        self._grid(m, masks, t)
        box = pygame.Rect(700, 40, 560, 460)
        self.screen.set_clip(box)
        self._face(m, t, box)
        self.screen.set_clip(None)
        self._ranking(ranking, pygame.Rect(700, 515, 560, 120))
        clock = f"{min(t, m.duration):5.1f} / {m.duration:.1f} s" + ("  (paused)" if paused else "")
        s.blit(self.font.render(clock, True, DIM), (20, 690))
        for i, line in enumerate(LEGEND):
            s.blit(self.font.render(line, True, DIM), (360, 650 + 26 * i))
        if not self.headless:
            pygame.display.flip()

    def _grid(self, m: Material, masks: dict[str, str], t: float) -> None:
        level = load_level(m.level)
        rows, cols = level.walls.shape
        cell = min(600 // cols, 600 // rows)
        x0, y0 = 40, 50
        i = m.state_at(t)
        state = m.states[min(i, len(m.states) - 1)]
        last = m.last_pickup(i)
        road = ROAD if last is None else _mix(ROAD, MASK_COLOURS[MASKS.index(masks[last])], 0.55)
        for y in range(rows):
            for x in range(cols):
                r = pygame.Rect(x0 + x * cell, y0 + y * cell, cell - 1, cell - 1)
                pygame.draw.rect(self.screen, WALL if level.walls[y, x] else road, r)
        for ox, oy, name in state["objects"]:
            mask = masks[name]
            r = pygame.Rect(x0 + ox * cell + 8, y0 + oy * cell + 8, cell - 17, cell - 17)
            pygame.draw.rect(self.screen, MASK_COLOURS[MASKS.index(mask)], r, border_radius=6)
            label = self.big.render(mask, True, (20, 20, 20))
            self.screen.blit(label, label.get_rect(center=r.center))
        hx, hy = state["head"]
        centre = (x0 + hx * cell + cell // 2, y0 + hy * cell + cell // 2)
        pygame.draw.circle(self.screen, AGENT, centre, cell // 2 - 6)

    def _face(self, m: Material, t: float, box: pygame.Rect) -> None:
        pygame.draw.rect(self.screen, (12, 12, 16), box)
        if m.video is not None and self._video_frame(m, t, box):
            return
        i = m.frame_at(t)
        f = m.frames
        if f is None or i is None or not bool(f.success[i]):
            msg = self.font.render("face not tracked", True, DIM)
            self.screen.blit(msg, msg.get_rect(center=box.center))
            return
        pose, au = np.nan_to_num(f.pose[i]), np.nan_to_num(f.au_r[i])
        pitch, yaw, roll = float(pose[3]), float(pose[4]), float(pose[5])

        def a(name: str) -> float:
            return float(au[_AU[name]]) if name in _AU else 0.0

        cx = box.centerx + yaw * 300
        cy = box.centery - 20 + pitch * 300
        rot = -roll

        def p(dx: float, dy: float) -> tuple[float, float]:
            return (
                cx + dx * math.cos(rot) - dy * math.sin(rot),
                cy + dx * math.sin(rot) + dy * math.cos(rot),
            )

        face = [
            p(135 * math.cos(k / 20 * math.pi), 170 * math.sin(k / 20 * math.pi)) for k in range(40)
        ]
        pygame.draw.polygon(self.screen, SKIN, face)
        brow_up = 6 * (a("AU01_r") + a("AU02_r")) / 2 - 6 * a("AU04_r")
        for side in (-1, 1):
            open_ = max(0.1, 1 - a("AU45_r") / 5)
            ex, ey = p(side * 55, -40)
            pygame.draw.ellipse(
                self.screen, (250, 250, 250), pygame.Rect(ex - 22, ey - 12 * open_, 44, 24 * open_)
            )
            pygame.draw.circle(self.screen, (40, 40, 50), (ex, ey), 7 * open_)
            inner = 4 * a("AU04_r")
            pygame.draw.line(
                self.screen,
                (90, 60, 40),
                p(side * 30, -75 - brow_up + inner),
                p(side * 85, -80 - brow_up),
                6,
            )
        curve = 8 * (a("AU12_r") + a("AU06_r") / 2) - 8 * a("AU15_r")
        gap = 5 * max(a("AU25_r"), a("AU26_r"))
        top = [p(x, 90 - curve * (1 - (x / 60) ** 2)) for x in range(-60, 61, 10)]
        bottom = [p(x, 90 + gap - curve * (1 - (x / 60) ** 2) * 0.6) for x in range(60, -61, -10)]
        pygame.draw.polygon(self.screen, (150, 50, 60), top + bottom)
        pygame.draw.lines(self.screen, (120, 30, 40), False, top, 3)
        note = self.font.render("no video: tracked head pose and AUs", True, DIM)
        self.screen.blit(note, (box.x + 8, box.bottom - 26))

    def _video_frame(self, m: Material, t: float, box: pygame.Rect) -> bool:
        try:
            import cv2
        except ImportError:
            return False
        path, stamps = m.video
        if self._video is None or getattr(self, "_video_path", None) != path:
            if self._video is not None:
                self._video.release()
            self._video, self._video_path = cv2.VideoCapture(path), path
            self._face_at = None
        i = int(np.searchsorted(stamps, t + m.clock_offset, side="right")) - 1
        if i < 0 or not self._video.isOpened():
            return False
        self._video.set(cv2.CAP_PROP_POS_FRAMES, i)
        ok, img = self._video.read()
        if not ok:
            return False
        x, y, side = self._crop_box(img, i)
        crop = cv2.cvtColor(img[y : y + side, x : x + side], cv2.COLOR_BGR2RGB)
        surf = pygame.image.frombuffer(crop.tobytes(), (side, side), "RGB")
        scaled = pygame.transform.smoothscale(surf, (box.h, box.h))
        self.screen.blit(scaled, scaled.get_rect(center=box.center))
        return True

    def _crop_box(self, img: np.ndarray, index: int) -> tuple[int, int, int]:
        """``(x, y, side)``: the square shown enlarged - the face dlib's HOG detector finds
        (re-detected every ``DETECT_EVERY`` video frames, its box held in between), with a
        margin; the centre of the picture where it finds none (or dlib is missing)."""
        h, w = img.shape[:2]
        if self._detector is None:
            try:
                from reaction.face.landmarks import DlibBackend

                self._detector = DlibBackend()
            except (ImportError, ValueError, RuntimeError, OSError):
                self._detector = False
        if self._detector and (
            self._face_at is None or abs(index - self._face_at[0]) >= DETECT_EVERY
        ):
            found = self._detector.detect(img) or self._detector.detect(img, 1.0)
            self._face_at = (index, found[0][0] if found else None)
        box = self._face_at[1] if self._face_at else None
        if box is None:
            side = min(h, w) * 2 // 3  # no face found: the centre, where the face usually sits
            return (w - side) // 2, (h - side) // 2, side
        left, top, right, bottom = box
        side = min(h, w, max(8, round(max(right - left, bottom - top) * FACE_MARGIN)))
        cx, cy = (left + right) // 2, (top + bottom) // 2
        x = min(max(0, cx - side // 2), w - side)
        y = min(max(0, cy - side // 2), h - side)
        return x, y, side

    def _ranking(self, ranking: list[str], box: pygame.Rect) -> None:
        self.screen.blit(self.font.render("Your ranking, best to worst:", True, TEXT), box.topleft)
        for k, label in enumerate(("best", "middle", "worst")):
            r = pygame.Rect(box.x + k * 180, box.y + 30, 160, 70)
            if k < len(ranking):
                mask = ranking[k]
                pygame.draw.rect(self.screen, MASK_COLOURS[MASKS.index(mask)], r, border_radius=8)
                text = self.big.render(mask, True, (20, 20, 20))
                self.screen.blit(text, text.get_rect(center=r.center))
            else:
                pygame.draw.rect(self.screen, DIM, r, 2, border_radius=8)
            self.screen.blit(self.font.render(label, True, DIM), (r.x, r.bottom + 4))

    # --- one participant -------------------------------------------------------------------------

    def run(
        self,
        m: Material,
        masks: dict[str, str],
        header: str,
        script: Iterator[tuple[str, Any]] | None,
    ) -> tuple[list[str], float] | None:
        """The proxy's ranking of ``m`` and the seconds it took, or None when stopped."""
        t, ranking, paused, started = 0.0, [], False, time.monotonic()
        clock = pygame.time.Clock()
        while True:
            self.draw(m, masks, t, ranking, header, paused)
            keys: list[str] = []
            if script is not None:
                cmd = next(script, None)
                if cmd is None:
                    return None
                kind, arg = cmd
                if kind == "wait" and not paused:
                    t = min(m.duration, t + arg)
                elif kind == "sleep":
                    time.sleep(arg)
                elif kind == "shot":
                    self.draw(m, masks, t, ranking, header, paused)
                    save_png(self.screen, Path(arg))
                elif kind == "key":
                    keys.append(arg)
            else:
                dt = clock.tick(30) / 1000
                if not paused:
                    t = min(m.duration, t + dt)
                for e in pygame.event.get():
                    if e.type == pygame.QUIT:
                        return None
                    if e.type == pygame.KEYDOWN and e.key in KEYS:
                        keys.append(KEYS[e.key])
            for k in keys:
                if k in MASK_OF_KEY and MASK_OF_KEY[k] not in ranking:
                    ranking.append(MASK_OF_KEY[k])
                elif k == "backspace" and ranking:
                    ranking.pop()
                elif k == "return" and len(ranking) == len(MASKS):
                    return ranking, time.monotonic() - started
                elif k == "space":
                    paused = not paused
                elif k == "right":
                    t = min(m.duration, t + 5.0)
                elif k == "escape":
                    return None
