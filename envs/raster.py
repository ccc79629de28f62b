"""Bird's-eye-view raster of a target agent's interaction space (channels-first uint8).

The static layers of a layout are drawn once, in the world frame, into images at the raster's
resolution covering ``layout.bounds``, packed into one 4-channel image (:func:`_pack_static`);
every :meth:`Rasterizer.render` cuts the target's view out of it with one ``cv2.warpAffine``,
decodes it into the channels and then draws the agents directly in the target frame.

Raster frame (see :mod:`envs.geometry` for the target frame): row 0 is farthest ahead
(``ahead_m``), column 0 is the target's left (``-side_m``). The centre of pixel (col ``c``, row
``r``) is the target-frame point ``x = -side_m + (c + 0.5) * mpp``, ``y = ahead_m - (r + 0.5) * mpp``.
World image pixel (``u``, ``v``) has its centre at ``(xmin + (u + 0.5) * mpp, ymax - (v + 0.5) * mpp)``
(north up).

Channels (:data:`CHANNELS`, all uint8):

=====================  ====================================================================
``drivable``           255 on the junction, the arm roads and the connectors (lane-wide sweeps)
``lane_direction``     lane centrelines; code 1..254 = heading relative to the target, 0 = none.
                       Relative heading = ``(code - 1) / 254 * 2 pi`` in [0, 2 pi), 0 = the
                       target's direction (:func:`decode_lane_direction`). Step 2 pi / 254.
``crosswalk``          255 on the drawn crosswalks
``sidewalk``           255 on the sidewalks (never where drivable)
``vehicle_signal``     each arm's stop line: red 255, yellow 170, green 85, none / unsignalized 0
``pedestrian_signal``  each arm's crosswalk: walk 255, flashing 160, don't walk 64, none 0
``target``             the target's box
``vehicles``           the other vehicles' boxes (class < PEDESTRIAN)
``pedestrians``        the other pedestrians' boxes (class == PEDESTRIAN)
=====================  ====================================================================

Agent boxes: with ``RasterConfig.fade_history`` history sample ``t`` of ``T`` (oldest first, the
last is the current one) is drawn with intensity ``round(255 * (t + 1) / T)``, newer over older;
without it only the current sample, at 255. A pixel belongs to a box when its centre lies inside the
box, so drawn areas are unbiased at any resolution; every box still covers at least one pixel.

Static polygon layers (road, crosswalks, sidewalks, signals) are drawn at a resolution of at most
0.125 m and sampled at the pixel centres, so kerbs sit where the layout puts them to within 1/16 m
and the distance to the road is accurate to ~0.1 m at 0.5 m/px.

Performance (2-core development CPU, OpenCV 5.1; ``python bench/sim_throughput.py``, 30 agents in
the scene, T = 5): ~0.06-0.07 ms at 0.5 m/px and ~0.8 ms at 0.1 m/px.

* Static layers: one nearest warp of the packed 4-channel image and one compiled decoding pass
  (:func:`_decode_static`) beat two 3-channel warps de-interleaved with ``cv2.split`` plus a
  ``cv2.LUT`` (0.5 m/px: ~20 vs ~35 us; a 100x100 warp costs ~12 us whatever its channels). cv2
  calls take their arguments positionally: keyword parsing costs ~6 us a call.
* Agents: all box corners come from a handful of vectorized numpy operations; compiled loops
  (numba) cull them (:func:`_cull`) and fill them (:func:`_place_boxes`, :func:`_fill_boxes`).
  Through cv2.fillPoly the boxes took ~80 us at 0.5 m/px (a Python call per group of boxes, each
  polygon converted separately, and extra passes because fillPoly's even-odd rule empties the
  overlap of two polygons of one call).
  A sample that the next one repeats exactly (an agent standing still) is skipped, being drawn
  over anyway.
* Threads: OpenCV's default (all cores) is left alone. It is neutral at 0.5 m/px and makes the
  0.1 m/px warps ~1.8x faster; ``cv2.setNumThreads`` is process-global, so the rasterizer never
  changes it (and calling it in a forked DataLoader worker deadlocks; a 100x100 warp runs on one
  thread anyway).
"""

from __future__ import annotations

import math

import cv2
import numba
import numpy as np

from .config import PEDESTRIAN, RasterConfig
from .geometry import target_to_world, world_to_target
from .layout import Layout

__all__ = [
    "CHANNELS",
    "Rasterizer",
    "decode_lane_direction",
    "heading_code",
    "VEHICLE_SIGNAL_VALUES",
    "PEDESTRIAN_SIGNAL_VALUES",
]

CHANNELS = (
    "drivable",
    "lane_direction",
    "crosswalk",
    "sidewalk",
    "vehicle_signal",
    "pedestrian_signal",
    "target",
    "vehicles",
    "pedestrians",
)
CH_DRIVABLE, CH_LANE, CH_CROSSWALK, CH_SIDEWALK, CH_VSIG, CH_PSIG, CH_TARGET, CH_VEHICLES, CH_PEDESTRIANS = range(9)

#: Pixel value per vehicle signal state (0 none, 1 red, 2 yellow, 3 green).
VEHICLE_SIGNAL_VALUES = (0, 255, 170, 85)
#: Pixel value per pedestrian signal state (0 none, 1 don't walk, 2 flashing, 3 walk).
PEDESTRIAN_SIGNAL_VALUES = (0, 64, 160, 255)

SHIFT = 4  # fixed-point fraction bits of polygon coordinates (cv2 ``shift``)
_ONE = 1 << SHIFT
LANE_LINE_WIDTH_M = 0.6
DISTANCE_RESOLUTION_M = 0.125  # the road and its distance transform are computed at least this fine
STOP_LINE_WIDTH_M = 1.0
_NCODES = 254
_TWO_PI = 2.0 * math.pi
_WARP_NEAREST = cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP
_WARP_LINEAR = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
# unrotated corner offsets of a box (complex col + i row, forward = -i): half width * _Q_W + half length * _Q_L
_Q_W = np.array([-1, 1, 1, -1], np.complex128)
_Q_L = np.array([-1j, -1j, 1j, 1j], np.complex128)
# raster channel offset (from CH_TARGET) of each class: vehicles 1, pedestrians 2
_CLASS_CHANNEL = np.array([1, 1, 1, 2], np.int64)
_UNSIGNED = {1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}


def heading_code(heading) -> np.ndarray:
    """World heading (rad) -> lane code 1..254: ``1 + round(((h mod 2 pi) / 2 pi) * 254) mod 254``."""
    frac = np.mod(np.asarray(heading, dtype=np.float64), _TWO_PI) / _TWO_PI
    return (1 + np.mod(np.rint(frac * _NCODES).astype(np.int64), _NCODES)).astype(np.uint8)


def _heading_shift(heading: float) -> int:
    """The code offset ``k`` of a target heading: ``round((h mod 2 pi) / 2 pi * 254) mod 254``."""
    return int(round((heading % _TWO_PI) / _TWO_PI * _NCODES)) % _NCODES


def decode_lane_direction(code_array) -> np.ndarray:
    """Relative lane heading (rad, in [0, 2 pi)) of ``lane_direction`` codes; nan where the code is 0.

    0 means the lane runs the target's way, pi against it; codes are ``1 + round(rel / 2 pi * 254)``.
    """
    c = np.asarray(code_array).astype(np.float64)
    return np.where(c == 0, np.nan, (c - 1.0) * (_TWO_PI / _NCODES))


def _fade_values(T: int) -> list[int]:
    """Intensity of history sample t of T: round(255 (t + 1) / T)."""
    return [int(math.floor(255 * (t + 1) / T + 0.5)) for t in range(T)]


@numba.njit(cache=True, nogil=True)
def _fill_boxes(planes, corners, values, chan):  # pragma: no cover  (compiled)
    """Fill convex quadrilaterals into ``planes`` [3, H, W] uint8, in order (later ones on top).

    ``corners`` [K, 4, 2] float (col, row) with pixel centres at integers, ``values`` [K] uint8,
    ``chan`` [K] plane index. A pixel is filled when its centre lies inside the box (rows and
    columns are taken half-open, so boxes sharing an edge never both take its pixels); a box that
    covers no pixel centre still marks the pixel under its centre. A compiled loop because the
    OpenCV route costs a Python call per box group plus numpy bookkeeping (about 80 us a raster),
    and cv2.fillPoly's even-odd rule drops the overlap of two boxes filled in one call.
    """
    H, W = planes.shape[1], planes.shape[2]
    for k in range(corners.shape[0]):
        y_lo, y_hi = corners[k, 0, 1], corners[k, 0, 1]
        for e in range(1, 4):
            y_lo = min(y_lo, corners[k, e, 1])
            y_hi = max(y_hi, corners[k, e, 1])
        r0 = max(0, int(math.ceil(y_lo)))
        r1 = min(H - 1, int(math.ceil(y_hi)) - 1)
        v, c_ = values[k], chan[k]
        drawn = False
        for r in range(r0, r1 + 1):
            y = float(r)
            x_lo, x_hi = 1e30, -1e30
            for e in range(4):
                x0, y0 = corners[k, e, 0], corners[k, e, 1]
                x1, y1 = corners[k, (e + 1) % 4, 0], corners[k, (e + 1) % 4, 1]
                if (y0 <= y < y1) or (y1 <= y < y0):
                    x = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
                    x_lo = min(x_lo, x)
                    x_hi = max(x_hi, x)
            if x_lo <= x_hi:
                c0 = max(0, int(math.ceil(x_lo)))
                c1 = min(W - 1, int(math.ceil(x_hi)) - 1)
                for c in range(c0, c1 + 1):
                    planes[c_, r, c] = v
                    drawn = True
        if not drawn:
            cx = 0.25 * (corners[k, 0, 0] + corners[k, 1, 0] + corners[k, 2, 0] + corners[k, 3, 0])
            cy = 0.25 * (corners[k, 0, 1] + corners[k, 1, 1] + corners[k, 2, 1] + corners[k, 3, 1])
            ci, ri = int(math.floor(cx + 0.5)), int(math.floor(cy + 0.5))
            if 0 <= ci < W and 0 <= ri < H:
                planes[c_, ri, ci] = v


@numba.njit(cache=True, nogil=True)
def _cull(z, w, hh, valid, reach, centre, half_hw):  # pragma: no cover  (compiled)
    """Flat indices ``t * N + n`` of the (sample, agent) boxes to draw, t-major (oldest sample first,
    so newer boxes are drawn over): valid; able to reach a pixel centre (the box lies inside its
    circumcircle: offset ``z - centre`` within ``reach`` per axis, plus ``half_hw`` for rows); and
    not exactly repeated by the next sample (an agent standing still; drawn over anyway).
    Comparisons only, so the same boxes as the numpy expressions this replaced (~10 us of calls).
    """
    T, N = z.shape
    sel = np.empty(T * N, np.int64)
    k = 0
    for t in range(T):
        for n in range(N):
            if not valid[t, n]:
                continue
            d = z[t, n] - centre
            if not (abs(d.real) <= reach[n] and abs(d.imag) <= reach[n] + half_hw):
                continue
            if t + 1 < T and valid[t + 1, n] and w[t, n] == w[t + 1, n] and hh[t, n] == hh[t + 1, n]:
                continue
            sel[k] = t * N + n
            k += 1
    return sel[:k]


@numba.njit(cache=True, nogil=True)
def _place_boxes(planes, off, z, sel, fade, chan):  # pragma: no cover  (compiled)
    """Fill the boxes ``sel`` (from :func:`_cull`): corner offsets ``off`` [K, 4] (rotated, fixed
    point, complex col + i row) about the positions ``z`` [T, N], values ``fade[t]``, planes
    ``chan[n]``. Additions and a power-of-two scaling only, so exactly the numpy results."""
    N = z.shape[1]
    K = sel.size
    corners = np.empty((K, 4, 2))
    values = np.empty(K, np.uint8)
    chans = np.empty(K, np.int64)
    inv = 1.0 / _ONE
    for j in range(K):
        t, n = sel[j] // N, sel[j] % N
        p = z[t, n]
        for e in range(4):
            c = off[j, e] + p
            corners[j, e, 0] = c.real * inv  # raster (col, row), pixel centres at integers
            corners[j, e, 1] = c.imag * inv
        values[j] = fade[t]
        chans[j] = chan[n]
    _fill_boxes(planes, corners, values, chans)


# The packed static image: 4 uint8 channels per world pixel (see _pack_static)
_LANE, _FLAGS, _VSIG, _PSIG = range(4)
_F_DRIVABLE, _F_CROSSWALK, _F_SIDEWALK = 1, 2, 4  # bits of the flags channel


def _pack_static(lanes, drivable, crosswalk, sidewalk) -> np.ndarray:
    """The static layers (uint8 world images, 0 = off) packed into one 4-channel uint8 image: the
    lane code; a flag byte with the drivable, crosswalk and sidewalk bits; the vehicle and the
    pedestrian signal values (0 until :meth:`Rasterizer.set_signals`).

    Why: a raster then cuts its static part out with one nearest warp instead of two 3-channel
    ones (a warp of 100x100 pixels costs ~12 us whatever its channels). Nearest sampling copies
    source pixels, so decoding them afterwards (:func:`_decode_static`) gives exactly the separate
    layers' warps; outside the image the warp's constant 0 decodes to 0 in every channel, as
    before. Why 4 channels of uint8: OpenCV's 8UC1/8UC3/8UC4 nearest warps pick the same source
    pixels as the old 8UC3 ones, but its 16-bit and 2-channel warps round some pixel centres that
    lie exactly half-way the other way (measured, OpenCV 5.1); and a pixel's 4 bytes are read as
    one uint32.
    """
    flags = np.where(drivable > 0, _F_DRIVABLE, 0) | np.where(crosswalk > 0, _F_CROSSWALK, 0) \
        | np.where(sidewalk > 0, _F_SIDEWALK, 0)
    zeros = np.zeros_like(lanes)
    return cv2.merge([lanes, flags.astype(np.uint8), zeros, zeros])


@numba.njit(cache=True, nogil=True)
def _decode_static(src, shift, out):  # pragma: no cover  (compiled)
    """Warped packed static pixels ``src`` [H, W, 4] uint8 -> ``out[0:6]``, and ``out[6:9]`` cleared.

    The lane code ``c`` is made relative to the target, whose heading code offset is ``shift``
    (:func:`_heading_shift`): ``1 + (c - 1 - shift) mod 254``, and 0 (no lane; 255 never occurs)
    stays 0: arithmetic rather than a table lookup, so that the loop vectorizes (a byte gather
    does not). ~8 us at 100x100, where the cv2.split and cv2.LUT calls it replaces took ~17 us.
    """
    n = src.shape[0] * src.shape[1]
    s = src.reshape(n * 4).view(np.uint32)  # one pixel per uint32, channel c in byte c (little-endian)
    o = out.reshape(out.shape[0], n)
    lane, drivable, crosswalk, sidewalk, vsig, psig = o[CH_LANE], o[CH_DRIVABLE], o[CH_CROSSWALK], \
        o[CH_SIDEWALK], o[CH_VSIG], o[CH_PSIG]
    k = np.int32(shift)
    for i in range(n):
        c = np.int32(s[i] & np.uint32(255))
        d = c - np.int32(1) - k
        d += np.int32(254) & (d >> np.int32(31))  # mod 254 (d >= -254)
        lane[i] = np.uint8((d + np.int32(1)) & -np.int32((c != 0) & (c != 255)))
    for i in range(n):
        w = s[i]
        drivable[i] = np.uint8(0) - np.uint8((w >> np.uint32(8)) & np.uint32(1))  # bit -> 0 / 255
        crosswalk[i] = np.uint8(0) - np.uint8((w >> np.uint32(9)) & np.uint32(1))
        sidewalk[i] = np.uint8(0) - np.uint8((w >> np.uint32(10)) & np.uint32(1))
    for i in range(n):
        w = s[i]
        vsig[i] = np.uint8((w >> np.uint32(16)) & np.uint32(255))
        psig[i] = np.uint8(w >> np.uint32(24))
    o[CH_TARGET:] = 0


class Rasterizer:
    """Renders :data:`CHANNELS` rasters of one :class:`~envs.layout.Layout` at one :class:`RasterConfig`.

    Arguments:
        layout: the junction; its static layers are drawn once here.
        config: extents and resolution; the raster is ``[9, config.height, config.width]`` uint8.

    Attributes worth knowing: ``height``, ``width``, ``mpp``; ``vehicle_signal_redraws`` and
    ``pedestrian_signal_redraws`` count how often :meth:`set_signals` redrew each signal layer.
    """

    def __init__(self, layout: Layout, config: RasterConfig):
        if not isinstance(layout, Layout):
            raise ValueError(f"layout must be an envs.layout.Layout, got {type(layout).__name__}")
        if not isinstance(config, RasterConfig):
            raise ValueError(f"config must be a RasterConfig, got {type(config).__name__}")
        self.layout = layout
        self.config = config
        self.mpp = mpp = float(config.meters_per_pixel)
        self.height, self.width = config.height, config.width
        self.num_arms = len(layout.arms)
        xmin, ymin, xmax, ymax = (float(b) for b in layout.bounds)
        self._xmin, self._ymax = xmin, ymax
        self.world_width = int(math.ceil((xmax - xmin) / mpp - 1e-9))
        self.world_height = int(math.ceil((ymax - ymin) / mpp - 1e-9))
        shape = (self.world_height, self.world_width)

        # static world layers (single channel while drawing)
        drivable, self._dist = self._drivable_and_distance(shape)

        lanes = np.zeros(shape, np.uint8)
        lane_line_px = max(1, int(round(LANE_LINE_WIDTH_M / mpp)))
        for line in layout.lane_centerlines():
            self._draw_coded_polyline(lanes, np.asarray(line, dtype=np.float64), lane_line_px)

        drawn = [c for c in range(len(layout.cross_drawn)) if layout.cross_drawn[c]]
        self._cross_polys = [np.asarray(layout.crossing_polygon(c), dtype=np.float64) for c in drawn]
        self._cross_arm = [int(layout.cross_arm[c]) for c in drawn]
        crosswalk = self._fill(shape, [(self._cross_polys, 255)])
        crosswalk[drivable == 0] = 0  # on the road by definition (kerb pixels may round either way)
        sidewalk = self._fill(shape, [(layout.sidewalk_polygons(), 255)])
        sidewalk[drivable > 0] = 0

        # stop lines as 1 m wide rectangles over the inbound lanes (polygons, so no round caps)
        self._stop_polys = []
        for a in layout.arms:
            p0, p1 = (np.asarray(p, dtype=np.float64) for p in layout.stop_line(a))
            d = 0.5 * STOP_LINE_WIDTH_M * np.asarray(a.u, dtype=np.float64)
            self._stop_polys.append(np.array([p0 - d, p1 - d, p1 + d, p0 + d]))

        # the signal layers are 0 outside one region around the junction: keep their masters as ROIs
        allp = self._wpx(np.concatenate(self._stop_polys + self._cross_polys))
        lo = np.maximum(np.floor(allp.min(0)).astype(int) - 2, 0)
        hi = np.minimum(np.ceil(allp.max(0)).astype(int) + 3, [self.world_width, self.world_height])
        hi = np.maximum(hi, lo)
        self._roi = (slice(int(lo[1]), int(hi[1])), slice(int(lo[0]), int(hi[0])))
        self._roi_origin = (int(lo[0]), int(lo[1]))
        roi_shape = (int(hi[1] - lo[1]), int(hi[0] - lo[0]))
        self._roi_shape = roi_shape
        self._vkey = self._pkey = bytes(self.num_arms)  # the signal states shown (uint8 bytes), all 0
        self.vehicle_signal_redraws = 0
        self._signal_cache: dict[tuple, np.ndarray] = {}
        self.pedestrian_signal_redraws = 0

        # the warp source: every static layer packed into one uint16 image (see _pack_static)
        self._static = _pack_static(lanes, drivable, crosswalk, sidewalk)
        self._crosswalk_roi = crosswalk[self._roi] > 0
        self._drivable01 = (drivable > 0).astype(np.uint8)

        H, W = self.height, self.width
        self._dsize = (W, H)
        self._buf = np.empty((H, W, 4), np.uint8)
        # pixel-map constants: world -> fixed-point raster pixel
        self._col0 = config.side_m / mpp - 0.5
        self._row0 = config.ahead_m / mpp - 0.5
        self._out_shape = (len(CHANNELS), H, W)
        # centre and half size of the raster (fixed point) for culling: pixel centres span 0..W-1
        self._centre_fix = complex((W - 1) * 0.5 * _ONE, (H - 1) * 0.5 * _ONE)
        self._half_w = (W - 1) * 0.5 * _ONE
        self._half_hw = (H - W) * 0.5 * _ONE  # added to the column half size gives the row half size
        self._fade_u8 = [np.array(_fade_values(t), np.uint8) for t in range(17)]
        self._box_cache = None

    # ------------------------------------------------------------------------------------------
    # drawing helpers (world image)
    def _wpx(self, pts, scale: int = 1) -> np.ndarray:
        """World points [..., 2] -> world-image pixel coordinates (u, v), float (``scale``: supersampling)."""
        p = np.asarray(pts, dtype=np.float64)
        m = self.mpp / scale
        return np.stack(((p[..., 0] - self._xmin) / m - 0.5, (self._ymax - p[..., 1]) / m - 0.5), -1)

    def _wfix(self, pts, scale: int = 1) -> np.ndarray:
        """World points [n, 2] -> int32 fixed-point world-image pixels for cv2 (``shift=SHIFT``)."""
        return np.rint(self._wpx(pts, scale) * _ONE).astype(np.int32)

    @property
    def _scale(self) -> int:
        """Supersampling of the polygon layers: fine pixels of at most DISTANCE_RESOLUTION_M."""
        return max(1, int(math.ceil(self.mpp / DISTANCE_RESOLUTION_M - 1e-9)))

    def _fill(self, shape: tuple[int, int], items, origin: tuple[int, int] = (0, 0)) -> np.ndarray:
        """A uint8 layer of ``shape`` (whose pixel (0, 0) is world-image pixel ``origin``) holding
        ``items`` = [(world polygons, value), ...] drawn in order.

        Drawn ``_scale`` times finer and sampled at the pixel centres, so that a pixel takes the value
        of the polygon covering its centre (cv2 alone also fills every pixel an outline touches).
        """
        k = self._scale
        fine = np.zeros((shape[0] * k, shape[1] * k), np.uint8)
        off = np.array(origin, np.int32) * (k * _ONE)
        for polys, value in items:
            for p in polys:  # one call each: a call fills by the even-odd rule, cancelling overlaps
                cv2.fillPoly(fine, [self._wfix(p, k) - off], int(value), cv2.LINE_8, SHIFT)
        return np.ascontiguousarray(fine[k // 2::k, k // 2::k])

    def _drivable_and_distance(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """The drivable layer (uint8 0/255) and the metres from each pixel centre to the drivable area.

        cv2 polygons also fill every pixel their outline touches, which makes a shape up to half a
        pixel fatter (at 0.5 m/px, 0.25 m per kerb). So the road is drawn at a resolution of at
        most 0.125 m, a pixel is drivable where the fine road covers its centre, and the distance is
        sampled bilinearly at the pixel centres from the fine distance transform. There,
        distanceTransform measures pixel centre to the nearest drivable pixel centre, and half a
        pixel less is the distance to that pixel's edge (exact for straight kerbs).
        """
        lay = self.layout
        scale = self._scale
        fine_mpp = self.mpp / scale
        fine = np.zeros((shape[0] * scale, shape[1] * scale), np.uint8)
        for poly in [lay.junction_polygon()] + [lay.arm_road_polygon(a) for a in lay.arms]:
            cv2.fillPoly(fine, [self._wfix(poly, scale)], 255, cv2.LINE_8, SHIFT)  # one call each (even-odd rule)
        # each connector as wide as the swept path of the longest vehicle on it (layout.connector_sweeps)
        for c, width in lay.connector_sweeps:
            px = max(1, int(round(width / fine_mpp)))
            cv2.polylines(fine, [self._wfix(c, scale)], False, 255, px, cv2.LINE_8, SHIFT)
        for poly in lay.sidewalk_strips():  # kerbs bound the sweeps
            cv2.fillPoly(fine, [self._wfix(poly, scale)], 0, cv2.LINE_8, SHIFT)
        off = (fine == 0).astype(np.uint8)
        dist = cv2.distanceTransform(off, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        dist = np.where(off > 0, (dist - 0.5) * fine_mpp, 0.0).astype(np.float32)
        if scale == 1:
            return fine, dist
        drivable = np.ascontiguousarray(fine[scale // 2::scale, scale // 2::scale])
        dist = cv2.resize(dist, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)  # at the pixel centres
        dist[drivable > 0] = 0.0
        return drivable, dist

    def _draw_coded_polyline(self, img: np.ndarray, line: np.ndarray, thickness: int) -> None:
        """Draw a polyline, each segment valued by its heading code; runs of equal code in one call."""
        if len(line) < 2:
            return
        d = np.diff(line, axis=0)
        keep = np.hypot(d[:, 0], d[:, 1]) > 1e-9
        if not keep.all():
            line = np.vstack((line[:1], line[1:][keep]))
            d = d[keep]
            if len(line) < 2:
                return
        codes = heading_code(np.arctan2(d[:, 1], d[:, 0]))
        fix = self._wfix(line)
        starts = np.concatenate(([0], np.flatnonzero(np.diff(codes.astype(np.int16))) + 1))
        ends = np.append(starts[1:], len(codes))
        for s, e in zip(starts, ends, strict=True):
            cv2.polylines(img, [fix[s:e + 1]], False, int(codes[s]), thickness, cv2.LINE_8, SHIFT)

    # ------------------------------------------------------------------------------------------
    # signals
    def set_signals(self, vehicle_state: np.ndarray, pedestrian_state: np.ndarray) -> None:
        """Set the signal layers from per-arm states (see :data:`VEHICLE_SIGNAL_VALUES`,
        :data:`PEDESTRIAN_SIGNAL_VALUES`). A layer is redrawn only when its state changed since the
        last call (initially all 0, both layers blank)."""
        self.set_signals_trusted(self._check_state(vehicle_state, "vehicle_state"),
                                 self._check_state(pedestrian_state, "pedestrian_state"))

    def set_signals_trusted(self, vehicle_state: np.ndarray, pedestrian_state: np.ndarray) -> None:
        """:meth:`set_signals` without the argument checks, for states known good: uint8 arrays of
        shape ``(num_arms,)`` holding 0..3, such as a dataset's stored signal states. (Another
        integer dtype still gives the right layers, only under separate cache entries.)"""
        vk, pk = vehicle_state.tobytes(), pedestrian_state.tobytes()
        if vk != self._vkey:
            layer = self._signal_cache.get(("v", vk))
            if layer is None:  # drawn once per state (a dataset loader jumps between states)
                v = vehicle_state
                items = [([poly], VEHICLE_SIGNAL_VALUES[v[a]]) for a, poly in enumerate(self._stop_polys) if v[a]]
                layer = self._cache_signal(("v", vk), self._fill(self._roi_shape, items, self._roi_origin))
                self.vehicle_signal_redraws += 1
            self._static[self._roi + (_VSIG,)] = layer
            self._vkey = vk
        if pk != self._pkey:
            layer = self._signal_cache.get(("p", pk))
            if layer is None:
                p = pedestrian_state
                items = [([poly], PEDESTRIAN_SIGNAL_VALUES[p[arm]])
                         for arm, poly in zip(self._cross_arm, self._cross_polys, strict=True) if p[arm]]
                layer = self._fill(self._roi_shape, items, self._roi_origin)
                layer[~self._crosswalk_roi] = 0  # exactly on the crosswalk layer
                layer = self._cache_signal(("p", pk), layer)
                self.pedestrian_signal_redraws += 1
            self._static[self._roi + (_PSIG,)] = layer
            self._pkey = pk

    def _cache_signal(self, key, layer: np.ndarray) -> np.ndarray:
        if len(self._signal_cache) >= 64:  # a few dozen states per junction; bound it anyway
            self._signal_cache.pop(next(iter(self._signal_cache)))
        self._signal_cache[key] = layer
        return layer

    def _check_state(self, state, name: str) -> np.ndarray:
        s = np.asarray(state)
        if s.shape != (self.num_arms,):
            raise ValueError(f"{name} must have shape ({self.num_arms},) (one state per arm), got {s.shape}")
        if s.dtype.kind not in "iub":
            raise ValueError(f"{name} must hold integer states 0..3, got dtype {s.dtype}")
        if s.size and (s.min() < 0 or s.max() > 3):
            raise ValueError(f"{name} states must be in 0..3, got {s.tolist()}")
        return s.astype(np.uint8)  # the dtype of set_signals_trusted's cache keys

    # ------------------------------------------------------------------------------------------
    # frames
    def _frame(self, origin, heading) -> tuple[float, float, float]:
        o = np.asarray(origin, dtype=np.float64)
        if o.shape != (2,):
            raise ValueError(f"origin must have shape (2,), got {o.shape}")
        h = np.asarray(heading, dtype=np.float64)
        if h.shape != ():
            raise ValueError(f"heading must be a scalar (rad), got shape {h.shape}")
        ox, oy, h = float(o[0]), float(o[1]), float(h)
        if not (math.isfinite(ox) and math.isfinite(oy) and math.isfinite(h)):
            raise ValueError(f"origin and heading must be finite, got {(ox, oy)}, {h}")
        return ox, oy, h

    def _warp_matrix(self, ox: float, oy: float, h: float) -> np.ndarray:
        """2x3 map from raster pixel (col, row) to world-image pixel (u, v) (for WARP_INVERSE_MAP)."""
        c, s = math.cos(h), math.sin(h)
        mpp = self.mpp
        uo = (ox - self._xmin) / mpp - 0.5
        vo = (self._ymax - oy) / mpp - 0.5
        a = 0.5 - self.config.side_m / mpp  # x_t / mpp = col + a
        b = self.config.ahead_m / mpp - 0.5  # y_t / mpp = b - row
        return np.array([[s, -c, uo + s * a + c * b], [c, s, vo + c * a - s * b]])

    def world_to_pixel(self, points, origin, heading) -> np.ndarray:
        """World points [..., 2] -> raster (col, row) [..., 2], float (pixel centres at integers)."""
        ox, oy, h = self._frame(origin, heading)
        p = np.asarray(points, dtype=np.float64)
        if p.ndim < 1 or p.shape[-1] != 2:
            raise ValueError(f"points must have shape [..., 2], got {p.shape}")
        t = world_to_target(p, (ox, oy), h)
        return np.stack(((t[..., 0] + self.config.side_m) / self.mpp - 0.5,
                         (self.config.ahead_m - t[..., 1]) / self.mpp - 0.5), -1)

    def distance_at(self, points) -> np.ndarray:
        """Metres from world points [..., 2] to the drivable area (0 on it), from the world-frame
        distance map (nearest pixel; points outside the map read the nearest border pixel)."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim < 1 or p.shape[-1] != 2:
            raise ValueError(f"points must have shape [..., 2], got {p.shape}")
        uv = np.rint(self._wpx(p)).astype(np.intp)
        h, w = self._dist.shape
        return self._dist[np.clip(uv[..., 1], 0, h - 1), np.clip(uv[..., 0], 0, w - 1)]

    def max_distance_at(self, points: list) -> float:
        """Largest :meth:`distance_at` over a few world points given as [(x, y), ...] (plain Python:
        for four box corners this is several times faster than the array path)."""
        dist, m = self._dist, self.mpp
        h, w = dist.shape
        best = 0.0
        for x, y in points:
            u = min(max(int(round((x - self._xmin) / m - 0.5)), 0), w - 1)
            v = min(max(int(round((self._ymax - y) / m - 0.5)), 0), h - 1)
            best = max(best, float(dist[v, u]))
        return best

    def pixel_to_world(self, colrow, origin, heading) -> np.ndarray:
        """Inverse of :meth:`world_to_pixel`: raster (col, row) [..., 2] -> world points [..., 2]."""
        ox, oy, h = self._frame(origin, heading)
        q = np.asarray(colrow, dtype=np.float64)
        if q.ndim < 1 or q.shape[-1] != 2:
            raise ValueError(f"colrow must have shape [..., 2], got {q.shape}")
        t = np.stack((-self.config.side_m + (q[..., 0] + 0.5) * self.mpp,
                      self.config.ahead_m - (q[..., 1] + 0.5) * self.mpp), -1)
        return target_to_world(t, (ox, oy), h)

    # ------------------------------------------------------------------------------------------
    # maps
    def world_layer(self, channel: int) -> np.ndarray:
        """A static channel (``0 <= channel < CH_TARGET``) as a world image [world_height,
        world_width] uint8, with the signals last set; the lane channel holds world heading codes
        (:func:`heading_code`). Decoded from the packed warp source, for inspection."""
        if not 0 <= channel < CH_TARGET:
            raise ValueError(f"channel must be a static channel in [0, {CH_TARGET}), got {channel!r}")
        c = (_FLAGS, _LANE, _FLAGS, _FLAGS, _VSIG, _PSIG)[channel]
        bit = {CH_DRIVABLE: _F_DRIVABLE, CH_CROSSWALK: _F_CROSSWALK, CH_SIDEWALK: _F_SIDEWALK}.get(channel)
        layer = self._static[..., c]
        return layer.copy() if bit is None else np.where(layer & bit, 255, 0).astype(np.uint8)

    def drivable_mask(self, origin, heading, out=None) -> np.ndarray:
        """uint8 [H, W]: 1 where drivable, 0 elsewhere (and outside the layout bounds)."""
        M = self._warp_matrix(*self._frame(origin, heading))
        out = self._check_plane(out, np.uint8, "out")
        cv2.warpAffine(self._drivable01, M, self._dsize, out, _WARP_NEAREST)
        return out

    def drivable_distance(self, origin, heading, out=None) -> np.ndarray:
        """float32 [H, W]: metres from each pixel centre to the nearest drivable pixel, 0 inside.

        Computed once per layout in the world frame and warped bilinearly. Beyond the layout bounds
        the value of the nearest border pixel is used (a lower bound; never 0, since nothing
        drivable touches the bounds).
        """
        M = self._warp_matrix(*self._frame(origin, heading))
        out = self._check_plane(out, np.float32, "out")
        cv2.warpAffine(self._dist, M, self._dsize, out, _WARP_LINEAR, cv2.BORDER_REPLICATE)
        return out

    def _check_plane(self, out, dtype, name: str) -> np.ndarray:
        shape = (self.height, self.width)
        if out is None:
            return np.empty(shape, dtype)
        if (not isinstance(out, np.ndarray) or out.shape != shape or out.dtype != dtype
                or not out.flags.c_contiguous):
            raise ValueError(f"{name} must be a C-contiguous {np.dtype(dtype).name} array of shape {shape}, got "
                             f"{getattr(out, 'dtype', type(out).__name__)} {getattr(out, 'shape', '')}")
        return out

    # ------------------------------------------------------------------------------------------
    def render(self, origin, heading, hist_xy, hist_heading, hist_valid, length, width, cls, target: int,
               out=None) -> np.ndarray:
        """Raster [9, H, W] uint8 of the view of a target at ``origin`` [2] (world m) with ``heading`` (rad).

        Arguments (world frame, T history samples oldest first, the last one current; N agents):
            hist_xy: [T, N, 2] positions; hist_heading: [T, N] rad; hist_valid: [T, N] bool (the
                samples marked valid must be finite; the others may hold anything)
            length, width: [N] box size in m; cls: [N] int (0 car, 1 van, 2 truck, 3 pedestrian)
            target: index in N of the target agent (drawn in the ``target`` channel)
            out: optional C-contiguous uint8 [9, H, W] to write into (fully overwritten)
        """
        ox, oy, h = self._frame(origin, heading)
        xy = np.ascontiguousarray(hist_xy, dtype=np.float64)
        if xy.ndim != 3 or xy.shape[2] != 2 or xy.shape[0] < 1:
            raise ValueError(f"hist_xy must have shape [T, N, 2] with T >= 1, got {xy.shape}")
        T, N = xy.shape[0], xy.shape[1]
        hh = np.asarray(hist_heading, dtype=np.float64)
        if hh.shape != (T, N):
            raise ValueError(f"hist_heading must have shape (T, N) = {(T, N)}, got {hh.shape}")
        valid = np.asarray(hist_valid)
        if valid.shape != (T, N):
            raise ValueError(f"hist_valid must have shape (T, N) = {(T, N)}, got {valid.shape}")
        if valid.dtype != np.bool_:
            valid = valid.astype(bool)
        ln = np.asarray(length, dtype=np.float64)
        if ln.shape != (N,):
            raise ValueError(f"length must have shape (N,) = ({N},), got {ln.shape}")
        wd = np.asarray(width, dtype=np.float64)
        if wd.shape != (N,):
            raise ValueError(f"width must have shape (N,) = ({N},), got {wd.shape}")
        cl = np.asarray(cls)
        if cl.shape != (N,):
            raise ValueError(f"cls must have shape (N,) = ({N},), got {cl.shape}")
        # (negative classes, seen unsigned, are out of range too)
        if cl.dtype.kind not in "iu" or (N and cl.view(_UNSIGNED[cl.itemsize]).max() > PEDESTRIAN):
            raise ValueError(f"cls must hold integer classes 0..{PEDESTRIAN}, got {cl!r}")
        ch = _CLASS_CHANNEL[cl]  # channel of each agent's boxes
        if isinstance(target, (bool, np.bool_)) or not isinstance(target, (int, np.integer)) or not 0 <= target < N:
            raise ValueError(f"target must be an agent index in [0, {N}), got {target!r}")
        if out is None:
            out = np.empty(self._out_shape, np.uint8)
        elif (not isinstance(out, np.ndarray) or out.shape != self._out_shape or out.dtype != np.uint8
              or not out.flags.c_contiguous):
            raise ValueError(f"out must be a C-contiguous uint8 array of shape {self._out_shape}, got "
                             f"{getattr(out, 'dtype', type(out).__name__)} {getattr(out, 'shape', '')}")

        return self._render(ox, oy, h, xy, hh, valid, ln, wd, ch, int(target), out)

    def render_trusted(self, origin, heading: float, hist_xy, hist_heading, hist_valid, length, width, cls,
                       target: int, out: np.ndarray) -> np.ndarray:
        """:meth:`render` without the argument checks, for callers whose arrays are known good
        (C-contiguous float64 ``hist_xy``/``hist_heading``/``length``/``width``, bool ``hist_valid``,
        integer ``cls`` in 0..3, a preallocated ``out``), such as :meth:`envs.world.World.raster`."""
        return self._render(float(origin[0]), float(origin[1]), float(heading), hist_xy, hist_heading, hist_valid,
                            length, width, _CLASS_CHANNEL[cls], int(target), out)

    def _render(self, ox, oy, h, xy, hh, valid, ln, wd, ch, target, out) -> np.ndarray:
        T = xy.shape[0]
        # static layers: one nearest warp of the packed image, decoded into out[0:6] by one compiled
        # pass that also clears the agent planes (positional arguments: cv2's keyword parsing costs
        # ~6 us a call)
        cv2.warpAffine(self._static, self._warp_matrix(ox, oy, h), self._dsize, self._buf, _WARP_NEAREST)
        _decode_static(self._buf, _heading_shift(h), out)

        if not self.config.fade_history and T > 1:
            xy, hh, valid, T = xy[-1:], hh[-1:], valid[-1:], 1
        ch[int(target)] = 0
        self._draw_agents(out, ox, oy, h, xy, hh, valid, ln, wd, ch, T)
        return out

    def _draw_agents(self, out, ox, oy, h, xy, hh, valid, ln, wd, ch, T) -> None:
        """Oriented boxes of every visible (sample, agent), filled by compiled loops.

        Positions and box offsets are complex numbers in fixed-point raster pixels (col + i row), so
        the arithmetic takes a handful of numpy operations (each costs about a microsecond); the
        culling and the filling, which only compare and add, are compiled (:func:`_cull`,
        :func:`_place_boxes`).
        """
        N = xy.shape[1]
        c, s = math.cos(h), math.sin(h)
        f = _ONE / self.mpp  # fixed-point units per metre
        # raster pixel of world w = x + i y: col + i row = conj(w - o) * f (sin h - i cos h) + (col0 + i row0)
        k = complex(s * f, -c * f)
        w = xy.view(np.complex128)[..., 0]
        z = np.conj(w)
        z *= k
        z += complex(self._col0 * _ONE, self._row0 * _ONE) - complex(ox, -oy) * k
        q, reach = self._boxes(ln, wd)
        sel = _cull(z, w, hh, valid, reach, self._centre_fix, self._half_hw)
        if sel.size == 0:
            return
        # the multiplications stay in numpy: its SIMD complex multiply rounds differently from a
        # compiled loop's (it fuses multiply-adds; measured), and the rasters must not change
        rot = np.exp(1j * (h - hh.ravel()[sel]))  # corner offsets are rotated by heading - h
        off = q[sel % N]
        off *= rot[:, None]
        fade = self._fade_u8[T] if T < len(self._fade_u8) else np.array(_fade_values(T), np.uint8)
        _place_boxes(out[CH_TARGET:CH_PEDESTRIANS + 1], off, z, sel, fade, ch)

    def _boxes(self, ln: np.ndarray, wd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per agent: the unrotated corner offsets (:meth:`_box_q`) and the culling reach (half the
        raster's width plus the box's circumradius), fixed point; cached for unchanged sizes."""
        sizes = ln.tobytes() + wd.tobytes()
        cache = self._box_cache
        if cache is not None and cache[0] == sizes:
            return cache[1], cache[2]
        q = self._box_q(ln, wd, _ONE / self.mpp)
        reach = self._half_w + np.abs(q[:, 0])
        self._box_cache = (sizes, q, reach)
        return q, reach

    def _box_q(self, ln: np.ndarray, wd: np.ndarray, f: float) -> np.ndarray:
        """[N, 4] complex: the corner offsets of each box before rotation, (-w - i l, w - i l, w + i l, -w + i l)
        with w, l the half width and length in fixed-point pixels."""
        hw = wd * (0.5 * f)
        hl = ln * (0.5 * f)
        return hw[:, None] * _Q_W + hl[:, None] * _Q_L
