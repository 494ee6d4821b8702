"""The sky stage: what every camera sees above the horizon, and the haze colour it sets for the ground and objects.

The sky is smooth, so it is evaluated once per frame for all cameras at once on a 1/:data:`SKY_DOWNSAMPLE`
resolution grid of ray directions (mirrored below the horizon: what a wet road reflects) and upsampled:
a zenith-to-horizon gradient of the town style's colours greyed by the clouds, a glow around the sun, and a
cloud layer :data:`CLOUD_HEIGHT_M` up, fixed in the world (wrapped value noise seeded by the town's name).
The distance haze takes the horizon colour (:func:`horizon_colour`) times the brightness.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from bevbench.geometry import pixel_rays_ego, scale_intrinsics
from bevbench.render.conditions import Conditions
from bevbench.render.materials import Style, stable_seed, value_noise
from bevbench.render.rig import Camera

CLOUD_HEIGHT_M = 1500.0
CLOUD_TEXEL_M = 60.0
SKY_DOWNSAMPLE = 4
_GREY = (186.0, 190.0, 196.0)  # overcast sky


def sky_size(cam: Camera) -> tuple[int, int]:
    """(width, height) of a camera's low-resolution sky grid."""
    return (max(2, cam.width // SKY_DOWNSAMPLE), max(2, cam.height // SKY_DOWNSAMPLE))


def horizon_colour(style: Style, cloudiness: float) -> np.ndarray:
    """RGB float32 [3] of the sky at the horizon: the style's horizon colour greyed by ``cloudiness``
    (brightness not included). The distance haze is this colour times the brightness."""
    grey = np.array(_GREY, np.float32)
    return np.asarray(style.sky_horizon, np.float32) * (1 - 0.5 * cloudiness) + grey * 0.5 * cloudiness


class Sky:
    """The sky of every camera of ``rig`` for one town (``style``; the clouds are seeded by ``town_name``)."""

    def __init__(self, rig: list[Camera], town_name: str, style: Style):
        self.style = style
        self.sizes = [sky_size(cam) for cam in rig]
        dirs = []
        for cam, size in zip(rig, self.sizes):
            K_lo = scale_intrinsics(cam.K, size[0] / cam.width, size[1] / cam.height)
            d_lo, _ = pixel_rays_ego(K_lo, cam.E, *size)
            d_lo[..., 2] = np.abs(d_lo[..., 2])
            dirs.append(d_lo.reshape(-1, 3).astype(np.float32))  # [h/4*w/4, 3] ego frame
        self.full_sizes = [(cam.width, cam.height) for cam in rig]
        self.dirs = np.concatenate(dirs)  # [sum of h/4*w/4, 3] every camera's sky rays, evaluated at once
        self.split = np.cumsum([len(d) for d in dirs])[:-1]
        dz = self.dirs[:, 2]
        up = dz > 0.015  # rays that see the cloud layer
        self._t = np.sqrt(np.clip(dz, 0.0, 1.0)).astype(np.float32)  # [N] horizon -> zenith
        k = np.where(up, CLOUD_HEIGHT_M / np.maximum(dz, 0.015), 0.0)
        self._cloud_xy = np.stack([k * self.dirs[:, 0], k * self.dirs[:, 1]], -1).astype(np.float32).reshape(-1, 1, 2)  # [N,1,2] m
        self._cloud_w = (np.clip(dz * 12.0, 0.0, 1.0) * up).astype(np.float32)  # [N] clouds thin out towards the horizon
        cloud_rng = np.random.default_rng(stable_seed("clouds", town_name))
        cloud = 0.6 * value_noise((256, 256), 24.0, cloud_rng) + 0.4 * value_noise((256, 256), 7.0, cloud_rng)
        self.cloud = np.ascontiguousarray(cloud.astype(np.float32))  # [256,256] in about [-1, 1]

    def colours(self, sun: np.ndarray, cond: Conditions, ego_xy: tuple[float, float], yaw: float) -> list[np.ndarray]:
        """Per camera the sky RGB float32 [n,3] along its low-resolution sky rays (ego frame, z >= 0; ``sun``
        [3] in the ego frame; the ego at world ``ego_xy`` metres, heading ``yaw`` degrees)."""
        return np.split(self._colour(sun, cond, ego_xy, yaw), self.split)

    def images(self, k: int, colour: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera ``k``'s sky as uint8 images: the low-resolution grid [h/4,w/4,3] from its :meth:`colours`
        and that grid upsampled to the camera's size [H,W,3]."""
        sw, sh = self.sizes[k]
        sky_u8 = np.clip(colour + 0.5, 0, 255).astype(np.uint8).reshape(sh, sw, 3)
        return sky_u8, cv2.resize(sky_u8, self.full_sizes[k], interpolation=cv2.INTER_LINEAR)

    def _colour(self, sun: np.ndarray, cond: Conditions, ego_xy: tuple[float, float], yaw: float) -> np.ndarray:
        """Sky RGB float32 [N,3] along every camera's low-resolution sky rays ``self.dirs`` [N,3]: horizon-to-zenith
        gradient, sun glow, clouds fixed in the world."""
        st = self.style
        cl = cond.cloudiness
        grey = np.array(_GREY, np.float32)
        zen = np.asarray(st.sky_zenith, np.float32) * (1 - 0.7 * cl) + grey * 0.7 * cl
        hor = horizon_colour(st, cl)
        cosang = self.dirs @ sun.astype(np.float32) - np.float32(1.0)  # [N] cos(angle to the sun) - 1
        glow = (np.exp(cosang * np.float32(60.0)) * np.float32(0.9) + np.exp(cosang * np.float32(4.0)) * np.float32(0.22)) * np.float32(1 - 0.6 * cl)
        cloud_col = np.array([236.0, 236.0, 238.0], np.float32) * (0.9 + 0.12 * float(np.clip(sun[2], 0, 1)))
        # colour = basis [N,4] @ colours [4,3]: (1 - cover) * (horizon + t (zenith - horizon) + glow * sun colour) + cover * cloud
        basis = np.empty((len(cosang), 4), np.float32)
        if cl > 0.02:  # clouds on a plane CLOUD_HEIGHT_M up, fixed in the world, wrapped noise
            c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
            to_tex = np.array([[c, -s, ego_xy[0]], [s, c, ego_xy[1]]]) / CLOUD_TEXEL_M  # ego cloud-plane offsets -> texels
            m = cv2.transform(self._cloud_xy, to_tex).reshape(1, -1, 2)  # |m| < 2000 texels: BORDER_WRAP wraps it
            nz = cv2.remap(self.cloud, m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)[0]  # [N]
            cover = np.clip((nz + np.float32(1.0)) * np.float32(0.5) - np.float32((1.0 - cl) * 0.85), 0.0, 0.35) * (self._cloud_w / np.float32(0.35))
            clear = np.float32(1.0) - cover
            basis[:, 0] = clear
            basis[:, 1] = self._t * clear
            basis[:, 2] = glow * clear
            basis[:, 3] = cover
        else:
            basis[:, 0] = 1.0
            basis[:, 1] = self._t
            basis[:, 2] = glow
            basis[:, 3] = 0.0
        colours = np.stack([hor, zen - hor, np.array([128.0, 120.0, 105.0], np.float32), cloud_col]) * np.float32(cond.brightness)
        return basis @ colours.astype(np.float32)  # [N,3]
