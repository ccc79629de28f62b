"""Colour top-down frames of a :class:`World` for people (debug view, never an observation).

The static map is drawn once per layout into a base image; each frame copies it and draws the
signals, agents and (optionally) one highlighted route with OpenCV. :class:`HumanWindow` shows
those same frames in a pygame window (``render_mode="human"``; the optional ``human`` extra,
``pip install -e ".[human]"``, installs pygame-ce).
"""

from __future__ import annotations

import os
import sys

import numpy as np

from .config import PEDESTRIAN
from .layout import ROAD_OVERRUN_M

__all__ = ["FrameRenderer", "HumanWindow", "check_human_display"]

# RGB colours
ROAD = (60, 60, 64)
GRASS = (118, 150, 96)
SIDEWALK = (190, 186, 176)
LANE_MARK = (235, 235, 235)
CENTRE_MARK = (240, 200, 60)
CROSSWALK = (245, 245, 245)
VEH_COLOURS = ((66, 135, 245), (156, 96, 220), (230, 140, 40))  # car, van, truck
EGO = (40, 200, 80)
PED = (235, 60, 60)
SIG = {1: (230, 40, 40), 2: (250, 200, 40), 3: (40, 210, 70)}
PED_SIG = {1: (200, 70, 70), 2: (240, 170, 60), 3: (90, 230, 120)}


class FrameRenderer:
    """Draws frames of ``world`` at ``meters_per_pixel`` (the whole junction, north up)."""

    def __init__(self, world, meters_per_pixel: float = 0.25, max_size: int = 720):
        import cv2  # noqa: F401  (fail early with a clear import error)

        self.world = world
        L = world.layout
        xmin, ymin, xmax, ymax = L.bounds
        mpp = max(meters_per_pixel, (xmax - xmin) / max_size)
        self.mpp = mpp
        self.origin = (xmin, ymax)
        self.size = (int(np.ceil((ymax - ymin) / mpp)), int(np.ceil((xmax - xmin) / mpp)))
        self.layout = L
        self.base = self._draw_base()

    def px(self, pts) -> np.ndarray:
        """World points [..., 2] -> fixed-point pixel coordinates (shift 4) as int32."""
        p = np.asarray(pts, dtype=np.float64)
        u = (p[..., 0] - self.origin[0]) / self.mpp - 0.5
        v = (self.origin[1] - p[..., 1]) / self.mpp - 0.5
        return np.rint(np.stack((u, v), axis=-1) * 16).astype(np.int32)

    def _draw_base(self) -> np.ndarray:
        import cv2

        L = self.layout
        img = np.empty((*self.size, 3), np.uint8)
        img[:] = GRASS
        for poly in L.sidewalk_polygons():
            cv2.fillPoly(img, [self.px(poly)], SIDEWALK, cv2.LINE_AA, 4)
        lw = L.config.lane_width_m
        road = [self.px(L.junction_polygon())] + [self.px(L.arm_road_polygon(a)) for a in L.arms]
        cv2.fillPoly(img, road, ROAD, cv2.LINE_AA, 4)
        for c, width in L.connector_sweeps:
            cv2.polylines(img, [self.px(c)], False, ROAD, max(1, int(round(width / self.mpp))), cv2.LINE_AA, 4)
        for poly in L.sidewalk_strips():  # kerbs bound the sweeps
            cv2.fillPoly(img, [self.px(poly)], SIDEWALK, cv2.LINE_AA, 4)
        # crosswalk stripes
        for c in np.flatnonzero(L.cross_drawn):
            a = L.arms[L.cross_arm[c]]
            r0, r1 = L.cross_center[c] - L.cross_half[c], L.cross_center[c] + L.cross_half[c]
            for lat in np.arange(-a.half_width + 0.3, a.half_width - 0.3, 1.0):
                stripe = [a.point(r0, lat), a.point(r1, lat), a.point(r1, lat + 0.5), a.point(r0, lat + 0.5)]
                cv2.fillPoly(img, [self.px(np.array(stripe))], CROSSWALK, cv2.LINE_AA, 4)
        # lane markings on the arms: centre line and lane dividers
        w1 = max(1, int(round(0.15 / self.mpp)))
        cw = L.config.crosswalk_width_m
        for a in L.arms:
            r_start = a.r0 + cw + 0.5
            r_stop = a.r_end + ROAD_OVERRUN_M
            cv2.polylines(img, [self.px(np.array([a.point(r_start, 0), a.point(r_stop, 0)]))], False,
                          CENTRE_MARK, w1, cv2.LINE_AA, 4)
            for k in range(1, a.lanes):
                for side in (1, -1):
                    for r in np.arange(r_start, r_stop, 6.0):
                        seg = np.array([a.point(r, side * k * lw), a.point(min(r + 3, r_stop), side * k * lw)])
                        cv2.polylines(img, [self.px(seg)], False, LANE_MARK, w1, cv2.LINE_AA, 4)
        return img

    def render(self, highlight: int | None = None, route_of: int | None = None) -> np.ndarray:
        """RGB frame [H, W, 3]; ``highlight`` a slot drawn as the ego, ``route_of`` a slot whose
        route is drawn."""
        import cv2

        w, L = self.world, self.layout
        img = self.base.copy()
        veh_sig, ped_sig = w.signals.state(w.time)
        lw = max(2, int(round(0.6 / self.mpp)))
        for a in L.arms:
            st = int(veh_sig[a.index])
            if st:
                p0, p1 = L.stop_line(a)
                cv2.line(img, tuple(self.px(p0)), tuple(self.px(p1)), SIG[st], lw, cv2.LINE_AA, 4)
            ps = int(ped_sig[a.index])
            if ps:
                for side in (1, -1):
                    centre = a.point(a.r0 + L.config.crosswalk_width_m / 2, side * (a.half_width + 0.6))
                    cv2.circle(img, tuple(self.px(centre)), int(0.5 / self.mpp * 16), PED_SIG[ps], -1, cv2.LINE_AA, 4)
        if route_of is not None and w.active[route_of] and route_of < w.V:
            pts = L.veh.xy[w.path[route_of]][: int(L.veh.length[w.path[route_of]] / L.veh.ds)]
            cv2.polylines(img, [self.px(pts)], False, EGO, max(1, int(0.4 / self.mpp)), cv2.LINE_AA, 4)
        act = np.flatnonzero(w.active)
        veh = act[w.cls[act] != PEDESTRIAN]
        if len(veh):
            c, s = np.cos(w.heading[veh]), np.sin(w.heading[veh])
            hl, hw = w.length[veh] / 2, w.width[veh] / 2
            f = np.stack((c, s), 1)
            r = np.stack((s, -c), 1)
            ctr = w.pos[veh]
            corners = np.stack((ctr + f * hl[:, None] + r * hw[:, None], ctr + f * hl[:, None] - r * hw[:, None],
                                ctr - f * hl[:, None] - r * hw[:, None], ctr - f * hl[:, None] + r * hw[:, None]), 1)
            for k, i in enumerate(veh):
                col = EGO if (i == highlight or w.external[i]) else VEH_COLOURS[int(w.cls[i]) % 3]
                cv2.fillPoly(img, [self.px(corners[k])], col, cv2.LINE_AA, 4)
                nose = ctr[k] + f[k] * hl[k] * 0.7
                cv2.circle(img, tuple(self.px(nose)), int(0.35 / self.mpp * 16), (250, 250, 250), -1, cv2.LINE_AA, 4)
        ped = act[w.cls[act] == PEDESTRIAN]
        rad = max(16, int(0.45 / self.mpp * 16))
        for i in ped:
            cv2.circle(img, tuple(self.px(w.pos[i])), rad, PED, -1, cv2.LINE_AA, 4)
        cv2.putText(img, f"t = {w.time:6.1f} s", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1,
                    cv2.LINE_AA)
        return img


HUMAN_INSTALL = 'pip install -e ".[human]"  (or: pip install pygame-ce)'
_HEADLESS_DRIVERS = ("offscreen", "dummy")


def _pygame():
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
    except ImportError as e:
        from gymnasium.error import DependencyNotInstalled

        raise DependencyNotInstalled(f'render_mode="human" needs pygame-ce, which is not installed: {HUMAN_INSTALL}; '
                                     'or use render_mode="rgb_array"') from e
    return pygame


def _no_display(why: str) -> RuntimeError:
    return RuntimeError(f'render_mode="human" needs a display: {why}. Run it in a desktop session (X11: DISPLAY, '
                        'Wayland: WAYLAND_DISPLAY), or set SDL_VIDEODRIVER=dummy for an invisible window (tests, CI), '
                        'or use render_mode="rgb_array"')


def check_human_display():
    """Raise a clear error unless a window can be shown; returns the pygame module.

    pygame-ce must be installed (:class:`gymnasium.error.DependencyNotInstalled` otherwise). With
    ``SDL_VIDEODRIVER`` set, SDL's choice is trusted (``dummy`` gives an invisible window); without
    it, on Linux and the BSDs, ``DISPLAY`` or ``WAYLAND_DISPLAY`` must be set, and SDL must not
    have fallen back to a headless driver (it silently picks ``offscreen`` when it finds no display).
    """
    pygame = _pygame()
    explicit = os.environ.get("SDL_VIDEODRIVER", "").strip()
    unix = not sys.platform.startswith(("win", "darwin", "cygwin"))
    if not explicit and unix and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise _no_display("neither DISPLAY nor WAYLAND_DISPLAY is set")
    try:
        pygame.display.init()
    except pygame.error as e:
        raise _no_display(f"SDL could not open one ({e})") from e
    driver = pygame.display.get_driver()
    if not explicit and driver in _HEADLESS_DRIVERS:
        pygame.display.quit()
        raise _no_display(f"SDL found none and fell back to its {driver!r} driver")
    return pygame


class HumanWindow:
    """A pygame window showing RGB frames [H, W, 3] (from :class:`FrameRenderer`) at ``fps``.

    Opens on the first frame and follows the frame size (a new layout may change it); closing it
    by hand stops further drawing. Pickles without its window (a copy opens its own)."""

    def __init__(self, title: str = "intersection-jam"):
        check_human_display()
        self.title = title
        self.closed = False
        self._screen = None
        self._clock = None

    def show(self, frame: np.ndarray, fps: float | None = None) -> None:
        if self.closed:
            return
        pygame = _pygame()
        h, w = frame.shape[:2]
        if self._screen is None or self._screen.get_size() != (w, h):
            if not pygame.display.get_init():
                pygame.display.init()
            self._screen = pygame.display.set_mode((w, h))
            pygame.display.set_caption(self.title)
            self._clock = pygame.time.Clock()
        for event in pygame.event.get():
            if event.type == pygame.QUIT:  # the user closed the window
                self.close()
                self.closed = True
                return
        pygame.surfarray.blit_array(self._screen, np.ascontiguousarray(frame.swapaxes(0, 1)))
        pygame.display.flip()
        if fps:
            self._clock.tick(fps)

    def close(self) -> None:
        if self._screen is not None:
            import pygame

            pygame.display.quit()
        self._screen = self._clock = None

    def __getstate__(self) -> dict:
        return {"title": self.title, "closed": self.closed}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state, _screen=None, _clock=None)
