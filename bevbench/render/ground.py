"""The ground stage: everything about a camera that is fixed for a rigid rig on flat ground, and the ground
of each frame sampled, lit and hazed from it.

With the ego origin on flat ground (z = 0 in the ego frame) and a rigid rig, each pixel's ray hits the ground
at a fixed ego point (:func:`bevbench.geometry.pixel_rays_ego`). :class:`CameraLUT` stores those points once,
sorted by mip level (chosen from each pixel's fixed ground footprint). Per frame one ``cv2.transform`` takes
them to texture pixels of the town's world-frame ground texture (:func:`bevbench.render.materials.ground_texture`)
with the ego pose, one ``cv2.remap`` per mip level samples the two levels around each pixel's footprint
(trilinear; :meth:`CameraLUT.ground_samples`), and one gather puts them in image order
(:meth:`CameraLUT.to_image`). This is exact: a world ground point projects through the stored K and E to the
pixel that shows it.

Lighting and distance haze (:meth:`CameraLUT.shade`): the haze per pixel depends only on the camera and the
fog, so the mip weights with ``1 - haze`` folded in and the added haze colour (:meth:`CameraLUT.haze_weights`)
are built once per (fog, haze colour) -- the renderer caches them -- and applied in uint8 (``cv2.multiply`` /
``cv2.add``); wet roads add a Fresnel sky reflection (float32, planar).
"""
from __future__ import annotations

import cv2
import numpy as np

from bevbench.geometry import UE4_TO_OPENCV
from bevbench.render.rig import Camera

MIP_ANISO_MAX = 1.6  # how much of the footprint's anisotropy (longest / shortest edge) the mip level follows
ROW = 1024  # remap maps are laid out in rows of this many points (cv2.remap wants sizes below 32767)


def _u8x4(w: np.ndarray) -> np.ndarray:
    """Weights in [0, 1] float [...] -> uint8 [..., 4] (x 255, rounded), the same in every channel."""
    u = np.clip(np.round(np.asarray(w, np.float64) * 255.0), 0, 255).astype(np.uint8)
    return cv2.merge([u, u, u, u]) if u.ndim == 2 and u.size else np.ascontiguousarray(np.repeat(u[..., None], 4, axis=-1))


class CameraLUT:
    """Everything about a camera that is fixed for a rigid rig on flat ground.

    Ground pixels (rays hitting z = 0 within ``max_distance``) are stored sorted by mip level, each level's
    run padded to a multiple of :data:`ROW`: per frame one ``cv2.transform`` maps their fixed ego ground
    points to texture pixels, one ``cv2.remap`` per mip level samples them, one ``cv2.blendLinear`` mixes
    each pixel's two levels (trilinear), and one gather puts them back in image order.
    """

    def __init__(self, cam: Camera, texel_m: float, levels: int, max_distance: float, sky_size: tuple[int, int]):
        self.cam = cam
        h, w = cam.height, cam.width
        d, c = cam.rays_ego()  # [H,W,3], [3]
        self.c = c
        dz = d[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(dz < -1e-6, -c[2] / dz, np.inf)  # [H,W] ray length to the ground, metres
        ground = np.isfinite(t) & (t < max_distance)
        self.range_m = np.where(np.isfinite(t), t, 1e9).astype(np.float32)  # [H,W] metres
        tt = np.where(ground, t, 0.0)
        gx = c[0] + tt * d[..., 0]  # [H,W] ego metres
        gy = c[1] + tt * d[..., 1]

        # Footprint: the longest edge of each pixel's ground quad (from the rays through the pixel corners).
        corners_x, corners_y, hit = self._corner_ground(cam)
        ex = np.hypot(np.diff(corners_x, axis=1), np.diff(corners_y, axis=1))  # [H+1,W]
        ey = np.hypot(np.diff(corners_x, axis=0), np.diff(corners_y, axis=0))  # [H,W+1]
        fu = np.maximum(ex[:-1], ex[1:])  # [H,W] metres, across the image
        fv = np.maximum(ey[:, :-1], ey[:, 1:])  # [H,W] metres, down the image
        # mip footprint between the geometric mean and the longest edge of the (anisotropic) pixel footprint:
        # sharp enough for lane markings, without aliasing along the viewing direction
        foot = np.sqrt(fu * fv) * np.minimum(np.sqrt(np.maximum(fu, fv) / np.maximum(np.minimum(fu, fv), 1e-9)), MIP_ANISO_MAX)
        ok = hit[:-1, :-1] & hit[1:, :-1] & hit[:-1, 1:] & hit[1:, 1:]
        foot = np.where(ok & np.isfinite(foot), foot, 1e6)
        level = np.clip(np.log2(np.maximum(foot / texel_m, 1e-6)), 0.0, levels - 1.0)
        l0 = np.floor(level).astype(np.int64).reshape(-1)  # [HW]
        frac = (level.reshape(-1) - l0).astype(np.float32)  # [HW] weight of level l0 + 1

        # ground pixels sorted by mip level; each level's run padded to whole rows of ROW points
        gidx = np.flatnonzero(ground.reshape(-1))
        gidx = gidx[np.argsort(l0[gidx], kind="stable")]
        pix, wt, srcs = [], [], []
        self.runs: list[tuple[int, int, int]] = []  # (level, start, stop) in the padded point list
        start = 0
        for lv in range(levels):
            sel = gidx[l0[gidx] == lv]
            if sel.size == 0:
                continue
            n_pad = -(-sel.size // ROW) * ROW
            full = np.concatenate([sel, np.full(n_pad - sel.size, sel[-1])])
            f = frac[full] if lv + 1 < levels else np.zeros(n_pad, np.float32)
            f[sel.size:] = 0.0
            pix.append(np.where(np.arange(n_pad) < sel.size, full, -1))
            srcs.append(full)
            wt.append(f)
            self.runs.append((lv, start, start + n_pad))
            start += n_pad
        n_pts = start
        pix = np.concatenate(pix) if pix else np.zeros(0, np.int64)
        wt = np.concatenate(wt) if wt else np.zeros(0, np.float32)
        src = np.concatenate(srcs) if srcs else np.zeros(0, np.int64)
        # ego ground points [P,1,2] float32 (cv2.transform input), their image pixels, the mip blend weights
        self.ground_xy = np.stack([gx.reshape(-1)[src], gy.reshape(-1)[src]], -1).astype(np.float32).reshape(-1, 1, 2)
        self.point_pixel = src.astype(np.intp)  # [P] flat image pixel of each point (pads repeat a real one)
        self.n_pts = n_pts
        self.w_hi = wt.reshape(-1, ROW) if n_pts else np.zeros((0, ROW), np.float32)  # [P/ROW, ROW]
        self.w_lo = (1.0 - self.w_hi).astype(np.float32)
        self.w_lo_u8 = _u8x4(self.w_lo)  # [P/ROW, ROW, 4] uint8 (x 1/255), for cv2.multiply
        self.w_hi_u8 = _u8x4(self.w_hi)
        # image pixel -> row in the point list (sky pixels read row 0 and are overwritten by the sky)
        inv = np.zeros(h * w, np.int64)
        inv[pix[pix >= 0]] = np.flatnonzero(pix >= 0)
        self.gather = inv.astype(np.intp)
        self.sky_mask = (~ground).astype(np.uint8)  # [H,W] 1 where the sky (or ground beyond max_distance) shows
        self.far_ramp = np.clip((self.range_m - 0.55 * max_distance) / (0.45 * max_distance), 0.0, 1.0).astype(np.float32)  # [H,W]
        self.range_pts = self.range_m.reshape(-1)[self.point_pixel]  # [P] metres, in point order
        self.far_pts = self.far_ramp.reshape(-1)[self.point_pixel]  # [P]
        self.ego_to_cv = cam.ego_to_cv()  # [3,4]
        cosv = np.abs(dz).astype(np.float32)
        fresnel = (0.04 + 0.96 * (1.0 - cosv) ** 5).astype(np.float32)  # [H,W] Schlick, for wet reflections
        self.fresnel_pts = (0.8 * fresnel.reshape(-1)[self.point_pixel]).reshape(-1, ROW).astype(np.float32)  # [P/ROW, ROW] x 0.8
        # where each ground point falls in the low-resolution sky (``sky_size`` = (w, h), as cv2.resize samples
        # it; the sky stage mirrors it below the horizon), for wet reflections
        self.sky_size = sky_size
        px, py = self.point_pixel % w, self.point_pixel // w
        sky_map = np.stack([(px + 0.5) * (self.sky_size[0] / w) - 0.5, (py + 0.5) * (self.sky_size[1] / h) - 0.5], -1
                           ).astype(np.float32).reshape(-1, ROW, 2)  # [P/ROW, ROW, 2]
        self.sky_map = cv2.convertMaps(sky_map, None, cv2.CV_16SC2) if n_pts else (None, None)  # fixed-point remap maps

    def haze_weights(self, fog: float, haze_rgb: np.ndarray) -> dict[str, np.ndarray]:
        """Everything fixed per camera and (fog, haze colour) -- per route, or per run of frames when the weather
        drifts (fog and cloudiness move in quantised steps) -- for the ground in point order:
        ``keep`` = 1 - haze float32 [P/ROW, ROW] (haze = max(1 - exp(-fog * range), far ramp)), the mip
        weights with ``keep`` folded in as uint8 [P/ROW, ROW, 4] (``w_lo``, ``w_hi``) and the added haze
        colour ``haze * haze_rgb`` as uint8 ``haze_rgba`` [P/ROW, ROW, 4] and float32 ``haze_planes`` 3 x
        [P/ROW, ROW] (``haze_rgb`` [3] float RGB)."""
        # about 0.1 ms per camera (planar, no [P,3] broadcasts), so a cache miss per frame is affordable
        hz = np.maximum(1.0 - np.exp(-float(fog) * self.range_pts), self.far_pts).astype(np.float32).reshape(-1, ROW)
        k2 = (1.0 - hz).astype(np.float32)  # keep
        rgb = np.asarray(haze_rgb, np.float32)
        planes = [hz * rgb[c] for c in range(3)]  # 3 x [P/ROW, ROW] float32 added haze colour
        u8 = [np.clip(np.round(p), 0, 255).astype(np.uint8) for p in planes]
        return {"keep": k2, "w_lo": _u8x4(self.w_lo * k2), "w_hi": _u8x4(self.w_hi * k2),
                "haze_rgba": cv2.merge(u8 + [np.zeros_like(u8[0])]) if self.n_pts else np.zeros((0, ROW, 4), np.uint8),
                "haze_planes": planes}

    def ground_samples(self, pyramid: list[np.ndarray], affine: np.ndarray, border: tuple) -> tuple[np.ndarray, np.ndarray]:
        """The ground texture RGBA uint8 at every ground point at its two mip levels: (lo, hi), each
        [P/ROW, ROW, 4]; ``affine`` [2,3] maps ego metres to level-0 texture pixels."""
        lo = np.empty((self.n_pts // ROW, ROW, 4), np.uint8)
        hi = np.empty_like(lo)
        if self.n_pts == 0:
            return lo, hi
        base = cv2.transform(self.ground_xy, affine).reshape(-1, ROW, 2)  # [P/ROW, ROW, 2] level-0 texture pixels
        for lv, a, b in self.runs:
            ra, rb = a // ROW, b // ROW
            lo[ra:rb] = cv2.remap(pyramid[lv], base[ra:rb] * np.float32(1.0 / (1 << lv)), None, cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=border)
            if lv + 1 < len(pyramid):
                hi[ra:rb] = cv2.remap(pyramid[lv + 1], base[ra:rb] * np.float32(1.0 / (2 << lv)), None, cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=border)
            else:
                hi[ra:rb] = lo[ra:rb]
        return lo, hi

    def to_image(self, pts_rgba: np.ndarray) -> np.ndarray:
        """Point-order RGBA uint8 [P/ROW, ROW, 4] -> image RGB uint8 [H,W,3] (sky pixels: garbage)."""
        h, w = self.cam.height, self.cam.width
        if self.n_pts == 0:
            return np.zeros((h, w, 3), np.uint8)
        img4 = np.take(pts_rgba.reshape(-1).view(np.uint32), self.gather).view(np.uint8).reshape(h, w, 4)
        return cv2.cvtColor(img4, cv2.COLOR_RGBA2RGB)

    def shade(self, lo: np.ndarray, hi: np.ndarray, haze: dict[str, np.ndarray], gain: float, wetness: float,
              sky_u8: np.ndarray) -> np.ndarray | None:
        """The lit, hazed ground in point order, RGBA uint8 [P/ROW, ROW, 4] (None when the camera sees no
        ground), from the two mip levels' samples ``lo``, ``hi`` (:meth:`ground_samples`), this camera's
        :meth:`haze_weights` ``haze``, the light ``gain`` of the ground and the low-resolution sky ``sky_u8``
        [h/4,w/4,3] (what wet asphalt reflects).

        Dry: lit albedo x (1 - haze) with the mip blend, plus the haze colour, all in uint8 with the weights
        fixed per (fog, haze colour). Wet (``wetness`` > 0): darker asphalt that mirrors the sky at grazing
        angles (Fresnel), in planar float32; the texture's alpha channel is the surface's wet reflectivity."""
        if self.n_pts == 0:
            return None
        if wetness > 0:
            inv255 = 1.0 / 255.0
            mixed = cv2.split(cv2.add(cv2.multiply(lo, self.w_lo_u8, scale=inv255), cv2.multiply(hi, self.w_hi_u8, scale=inv255)))
            wet = mixed[3].astype(np.float32) * np.float32(wetness / 255.0)  # [P/ROW, ROW] wet reflectivity
            k = wet * self.fresnel_pts  # sky reflection (Fresnel x 0.8 folded in)
            keep = haze["keep"]
            a = (np.float32(gain) - np.float32(0.45 * gain) * wet) * (np.float32(1.0) - k) * keep
            b = k * keep
            sky_p = cv2.split(cv2.remap(sky_u8, self.sky_map[0], self.sky_map[1], cv2.INTER_LINEAR,
                                        borderMode=cv2.BORDER_REPLICATE))  # 3 x [P/ROW, ROW] mirrored sky
            hp = haze["haze_planes"]
            return cv2.merge([cv2.convertScaleAbs(mixed[c] * a + sky_p[c] * b + hp[c]) for c in range(3)] + [mixed[3]])
        sc = gain / 255.0
        return cv2.add(cv2.add(cv2.multiply(lo, haze["w_lo"], scale=sc), cv2.multiply(hi, haze["w_hi"], scale=sc)), haze["haze_rgba"])

    def compose(self, pts_rgba: np.ndarray | None, sky: np.ndarray) -> np.ndarray:
        """The camera image RGB uint8 [H,W,3]: the shaded ground points ``pts_rgba`` (:meth:`shade`) in image
        order, the full-resolution ``sky`` [H,W,3] wherever the ground does not show."""
        if pts_rgba is None:
            return sky
        img = self.to_image(pts_rgba)
        cv2.copyTo(sky, self.sky_mask, img)
        return img

    @staticmethod
    def _corner_ground(cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ground (x, y) ego metres [H+1,W+1] of the rays through pixel corners, and whether they hit."""
        u, v = np.meshgrid(np.arange(cam.width + 1, dtype=np.float64), np.arange(cam.height + 1, dtype=np.float64))
        pix = np.stack([u, v, np.ones_like(u)], -1)
        d = (pix @ np.linalg.inv(cam.K).T) @ UE4_TO_OPENCV @ cam.E[:3, :3].T  # [H+1,W+1,3] ego
        c = cam.E[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(d[..., 2] < -1e-9, -c[2] / d[..., 2], np.inf)
        hit = np.isfinite(t)
        tt = np.where(hit, t, 0.0)
        return c[0] + tt * d[..., 0], c[1] + tt * d[..., 1], hit
