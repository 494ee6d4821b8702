"""The object stage: scene objects (prisms) drawn over the ground and the sky of one camera.

Per frame and camera, for every candidate prism near the ego at once (:class:`bevbench.render.prisms.PrismTable`):
cull (behind the camera, outside the image, sub-pixel, fully hazed), project all vertices with the same E
(one matrix product), find the side faces facing the camera, light them (:class:`~bevbench.render.conditions.Light`),
fade them into the distance haze and colour them; faces through the near plane (:data:`NEAR_M`) are clipped
(Sutherland-Hodgman, vectorised). Then far to near (painter's algorithm) each face is one anti-aliased
sub-pixel ``cv2.fillConvexPoly`` and each run of same-coloured facade quads (windows, frames, bands, vehicle
glass, wheels, lights) one ``cv2.fillPoly``. Window detail is drawn on faces at least 6 px tall, window
frames only where at least :data:`FRAME_MIN_PX` wide. Thin objects are one silhouette; tree crowns a shaded
silhouette plus a lit inner blob shifted towards the sun.
"""
from __future__ import annotations

import cv2
import numpy as np

from bevbench.render.conditions import Light
from bevbench.render.ground import CameraLUT
from bevbench.render.prisms import PrismTable

NEAR_M = 0.05  # near clipping plane, metres along the optical axis
FRAME_MIN_PX = 0.35  # window frames narrower than this (pixels) are left out: they would only blur the pane's edge
_SHIFT = 4  # sub-pixel bits of cv2 polygon coordinates
_SUB = float(1 << _SHIFT)


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon [N,3] (OpenCV camera frame) against z >= near."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def _clip_quads_near(quads: np.ndarray, near: float) -> tuple[np.ndarray, np.ndarray]:
    """Sutherland-Hodgman clip of quads [C,4,3] (OpenCV camera frame) against z >= near, vectorised: up to 8
    candidate points per quad [C,8,3] (vertex i, then the crossing on edge i -> i+1) and which are kept [C,8]."""
    a = quads
    b = np.roll(quads, -1, axis=1)
    ina, inb = a[..., 2] >= near, b[..., 2] >= near  # [C,4]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(ina != inb, (near - a[..., 2]) / (b[..., 2] - a[..., 2]), 0.0)
    cross = a + t[..., None] * (b - a)
    pts = np.stack([a, cross], 2).reshape(len(quads), 8, 3)
    valid = np.stack([ina, ina != inb], 2).reshape(len(quads), 8)
    return pts, valid


def _clip_cloud(cvp: np.ndarray, near: float) -> np.ndarray:
    """Points [M,3] whose projected convex hull is the silhouette of the convex hull of ``cvp`` [N,3] (OpenCV
    camera frame) clipped to z >= near: the points in front plus where every front-behind pair crosses."""
    front = cvp[:, 2] >= near
    a, b = cvp[front], cvp[~front]
    if len(a) == 0:
        return a
    t = (near - a[:, None, 2]) / (b[None, :, 2] - a[:, None, 2])  # [A,B] in (0, 1]
    cross = a[:, None, :] + t[..., None] * (b[None, :, :] - a[:, None, :])  # [A,B,3]
    return np.concatenate([a, cross.reshape(-1, 3)])


def draw_objects(img: np.ndarray, lut: CameraLUT, table: PrismTable, ids: np.ndarray, W2E: np.ndarray, light: Light,
                 haze_col: np.ndarray, *, object_distance: float, sky_horizon) -> None:
    """Draw the prisms ``ids`` of ``table`` into ``img`` (RGB uint8 [H,W,3]) of the camera ``lut`` far to near
    (painter's algorithm). ``W2E`` [4,4] is world -> ego, ``haze_col`` [3] the haze colour; objects fade into
    the haze towards ``object_distance`` metres; glass reflects ``sky_horizon`` (RGB).

    All per-object numbers (culling, haze, face visibility, lighting, colours, projections of faces and
    facade quads) are computed for every candidate at once; the loop only hands int32 sub-pixel polygons
    to ``cv2.fillConvexPoly`` / ``cv2.fillPoly`` (one call per face, and per run of same-coloured quads)."""
    if len(ids) == 0:
        return
    cam = lut.cam
    K = cam.K
    w, h = cam.width, cam.height
    M = lut.ego_to_cv @ W2E  # [3,4] world -> OpenCV camera
    cam_w = np.array([W2E[0, 0] * lut.c[0] - W2E[0, 1] * lut.c[1], W2E[0, 1] * lut.c[0] + W2E[0, 0] * lut.c[1], lut.c[2]])
    cam_w[:2] += ((W2E[0, 0], -W2E[0, 1]), (W2E[0, 1], W2E[0, 0])) @ -W2E[:2, 3]  # camera centre in the world [3]
    # vectorised culling of all candidates: behind the camera, outside the image, smaller than a pixel
    nvert = table.nvert[ids]
    starts = np.concatenate([[0], np.cumsum(nvert)[:-1]])
    vsel = np.repeat(table.vstart[ids] - starts, nvert) + np.arange(int(nvert.sum()))
    cv_all = table.verts[vsel] @ M[:, :3].T + M[:, 3]  # [V,3] camera frame
    z = cv_all[:, 2]
    zmax = np.maximum.reduceat(z, starts)
    zmin = np.minimum.reduceat(z, starts)
    zc = np.maximum(z, NEAR_M)
    u = (K[0, 0] * cv_all[:, 0] + K[0, 2] * zc) / zc
    v = (K[1, 1] * cv_all[:, 1] + K[1, 2] * zc) / zc
    umin, umax = np.minimum.reduceat(u, starts), np.maximum.reduceat(u, starts)
    vmin, vmax = np.minimum.reduceat(v, starts), np.maximum.reduceat(v, starts)
    straddle = zmin < NEAR_M
    inside = (umax >= 0) & (umin <= w) & (vmax >= 0) & (vmin <= h) & ((umax - umin) + (vmax - vmin) >= 1.0)
    keep = (zmax >= NEAR_M) & (straddle | inside)
    # haze by distance, and a fade-in towards the object range so that nothing pops into view
    dist = np.hypot(table.centroids[ids, 0] - cam_w[0], table.centroids[ids, 1] - cam_w[1])
    od = object_distance
    haze = np.maximum(1.0 - np.exp(-light.cond.fog * dist), np.clip((dist - 0.6 * od) / (0.4 * od), 0.0, 1.0))
    keep &= haze < 0.995
    if not keep.any():
        return
    kept = np.flatnonzero(keep)
    ids, starts, nvert, dist, haze, straddle = ids[kept], starts[kept], nvert[kept], dist[kept], haze[kept], straddle[kept]
    # sub-pixel int32 image points of every vertex (cv2 puts pixel centres at integers, ours are at +0.5)
    pts = np.round((np.stack([np.clip(u, -16384.0, 16384.0), np.clip(v, -16384.0, 16384.0)], -1) - 0.5) * _SUB).astype(np.int32)
    front = z >= NEAR_M
    bright = light.cond.brightness
    hc = np.asarray(haze_col, np.float64)
    fade = (1.0 - haze)[:, None]  # [n,1]
    hz = hc[None, :] * haze[:, None]  # [n,3]
    mode = table.mode[ids]

    # ---- side faces of all "faces" objects: visibility, lighting, colour, image polygon, height
    fc = table.fcount[ids]
    fk = np.repeat(np.arange(len(ids)), fc)  # [F] kept object of each face
    fo = np.repeat(np.cumsum(fc) - fc, fc)
    fid = table.fstart[ids][fk] + (np.arange(int(fc.sum())) - fo)  # [F] global face ids
    lv = table.face_lv[fid]  # [F,4] local vertex indices
    v0 = table.verts[table.vstart[ids][fk] + lv[:, 0], :2]  # [F,2] world, first vertex of each face
    nrm = table.face_normal[fid]
    vis = np.einsum("ij,ij->i", nrm[:, :2], cam_w[None, :2] - v0) > 0
    fk, fid, lv, nrm = fk[vis], fid[vis], lv[vis], nrm[vis]
    vidx = starts[fk][:, None] + lv  # [F,4] rows of cv_all / pts
    lam = light.ambient + light.diffuse * np.maximum(nrm @ light.sun, 0.0)  # [F] side lighting
    fcol = np.clip(table.wall[ids[fk]] * (lam * bright)[:, None] * fade[fk] + hz[fk], 0.0, 255.0).tolist()
    fpts = pts[vidx]  # [F,4,2]
    vv = v[vidx]
    tall = vv.max(1) - vv.min(1) >= 6.0  # facade detail only where it can be seen
    allf = front[vidx].all(1)
    face_poly: list = list(fpts)
    cut = np.flatnonzero(~allf)
    if len(cut):  # faces through the near plane (objects at the camera): clipped, all at once
        cpts, cvalid = _clip_quads_near(cv_all[vidx[cut]], NEAR_M)  # [C,8,3], [C,8]
        uvw = cpts @ K.T
        cuv = np.clip(uvw[..., :2] / np.maximum(uvw[..., 2:3], NEAR_M), -16384.0, 16384.0)  # [C,8,2]
        csub = np.round((cuv - 0.5) * _SUB).astype(np.int32)
        big = np.where(cvalid, cuv[..., 1], -np.inf).max(1) - np.where(cvalid, cuv[..., 1], np.inf).min(1)
        nval = cvalid.sum(1)
        for j, f in enumerate(cut.tolist()):
            face_poly[f] = csub[j][cvalid[j]] if nval[j] >= 3 else None
        tall[cut] = (nval >= 3) & (big >= 6.0)
    fa = np.searchsorted(fk, np.arange(len(ids)))  # faces of kept object k: fa[k]:fb[k]
    fb = np.searchsorted(fk, np.arange(len(ids)), side="right")

    # ---- facade quads on visible, tall faces: one projection for all, colours per quad, runs per group
    qc = table.qcount[ids]
    runs_a = runs_b = np.zeros(len(ids), np.int64)
    if qc.any():
        tall_face = np.zeros(len(table.face_normal), bool)
        tall_face[fid[tall]] = True
        lam_face = np.zeros(len(table.face_normal))
        lam_face[fid] = lam
        qk = np.repeat(np.arange(len(ids)), qc)
        qo = np.repeat(np.cumsum(qc) - qc, qc)
        qid = table.qstart[ids][qk] + (np.arange(int(qc.sum())) - qo)  # [Q] global quad ids
        sel = tall_face[table.quad_face[qid]]
        qk, qid = qk[sel], qid[sel]
        cvq = table.quads[qid] @ M[:, :3].T + M[:, 3]  # [Q,4,3] camera frame
        zq = cvq[..., 2].min(1)
        feat = table.quad_feature[qid]
        ok = (zq >= NEAR_M) & ((feat == 0.0) | (K[0, 0] * feat >= FRAME_MIN_PX * zq))  # frames only where >= FRAME_MIN_PX wide
        qk, qid, cvq = qk[ok], qid[ok], cvq[ok]
        uvw = cvq @ K.T
        qpts = np.clip(np.round((uvw[..., :2] / uvw[..., 2:3] - 0.5) * _SUB), -(2**20), 2**20).astype(np.int32)  # [Q,4,2]
        if len(qid):
            grp = table.quad_group[qid]
            rs = np.flatnonzero(np.r_[True, grp[1:] != grp[:-1]])  # run starts
            re = np.r_[rs[1:], len(grp)]
            rq = qid[rs]
            ks = table.quad_sky[rq]
            lq = lam_face[table.quad_face[rq]]
            gain = np.where(ks > 0, 0.6 + 0.4 * lq, lq)
            sky_refl = np.asarray(sky_horizon, np.float64) * bright * 0.85
            rk = qk[rs]
            c = table.quad_colour[rq] * ((1 - ks) * gain * bright)[:, None] + sky_refl[None, :] * ks[:, None]
            rcol = np.clip(c * fade[rk] + hz[rk], 0.0, 255.0).tolist()
            runs_a = np.searchsorted(rk, np.arange(len(ids)))
            runs_b = np.searchsorted(rk, np.arange(len(ids)), side="right")
            rs, re = rs.tolist(), re.tolist()

    # ---- thin objects and tree crowns: colours per object
    shade = table.wall[ids] * fade * bright
    col_hull = np.clip(shade * (light.ambient + 0.5 * light.diffuse) + hz, 0, 255).tolist()
    col_dark = np.clip(shade * (light.ambient * 0.85) + hz, 0, 255).tolist()
    col_lit = np.clip(shade * (light.ambient + 0.9 * light.diffuse) + hz, 0, 255).tolist()
    # crowns: the lit inner blob is the silhouette scaled by 0.72 about its box centre and shifted towards
    # the sun side and the top by 12 % of its height: the same affine map for every vertex of an object
    sun_uv = (M[:, :3] @ light.sun)[:2]
    blob = mode == 2
    lit_pts = None
    if blob.any():
        bc_u = np.repeat(0.5 * (umin + umax)[kept], nvert)
        bc_v = np.repeat(0.5 * (vmin + vmax)[kept], nvert)
        ext = np.repeat((vmax - vmin)[kept], nvert)
        rows = np.repeat(starts, nvert) + (np.arange(int(nvert.sum())) - np.repeat(np.cumsum(nvert) - nvert, nvert))
        lu = bc_u + (u[rows] - bc_u) * 0.72 + sun_uv[0] * 0.12 * ext
        lv_ = bc_v + (v[rows] - bc_v) * 0.72 + (-abs(sun_uv[1]) - 0.4) * 0.12 * ext
        lit_pts = np.round((np.stack([lu, lv_], -1) - 0.5) * _SUB).astype(np.int32)  # [sum nvert, 2] in kept order
        lit_start = (np.cumsum(nvert) - nvert).tolist()
    top_light = light.top  # roofs: lit like the ground

    aa, sh = cv2.LINE_AA, _SHIFT
    fill_convex, fill_poly = cv2.fillConvexPoly, cv2.fillPoly
    starts_l, nvert_l, mode_l, strad_l = starts.tolist(), nvert.tolist(), mode.tolist(), straddle.tolist()
    fa_l, fb_l = fa.tolist(), fb.tolist()
    ra_l, rb_l = np.asarray(runs_a).tolist(), np.asarray(runs_b).tolist()
    for k in np.argsort(-dist, kind="stable").tolist():
        s0, n = starts_l[k], nvert_l[k]
        if mode_l[k]:  # hull / blob: the silhouette of the projected vertices
            if strad_l[k]:
                cloud = _clip_cloud(cv_all[s0 : s0 + n], NEAR_M)
                if len(cloud) < 3:
                    continue
                uv = (cloud @ K.T)[:, :2] / cloud[:, 2:3]
                hull = cv2.convexHull(np.round((np.clip(uv, -16384.0, 16384.0) - 0.5) * _SUB).astype(np.int32))
            else:
                hull = cv2.convexHull(pts[s0 : s0 + n])
            if mode_l[k] == 1:
                fill_convex(img, hull, col_hull[k], aa, sh)
            else:  # crown: shadowed silhouette, then a lit inner blob shifted towards the sun side and the top
                fill_convex(img, hull, col_dark[k], aa, sh)
                if not strad_l[k]:
                    a0 = lit_start[k]
                    fill_convex(img, cv2.convexHull(lit_pts[a0 : a0 + n]), col_lit[k], aa, sh)
            continue
        for f in range(fa_l[k], fb_l[k]):
            poly = face_poly[f]
            if poly is not None:
                fill_convex(img, poly, fcol[f], aa, sh)
        oid = int(ids[k])
        if cam_w[2] > table.z1[oid] or cam_w[2] < table.z0[oid]:  # roof seen from above, or bottom from below
            nv = int(table.nside[oid])
            ring = cv_all[s0 + nv : s0 + 2 * nv] if cam_w[2] > table.z1[oid] else cv_all[s0 + nv - 1 : s0 - 1 if s0 else None : -1]
            poly = _project_poly(ring, not strad_l[k], K)
            if poly is not None:
                if cam_w[2] > table.z1[oid]:
                    c = table.roof[oid] * (top_light * (1 - haze[k])) + hc * haze[k]
                else:
                    c = table.wall[oid] * (1 - haze[k]) * (light.ambient * 0.7 * bright) + hc * haze[k]
                fill_convex(img, np.round((poly - 0.5) * _SUB).astype(np.int32), np.clip(c, 0, 255).tolist(), aa, sh)
        for r in range(ra_l[k], rb_l[k]):
            fill_poly(img, qpts[rs[r] : re[r]], rcol[r], aa, sh)


def _project_poly(cvpoly: np.ndarray, all_front: bool, K: np.ndarray) -> np.ndarray | None:
    """Camera-frame polygon [N,3] -> image points [M,2] (near-plane clipped unless ``all_front``), or None."""
    if not all_front:
        cvpoly = _clip_near(cvpoly, NEAR_M)
        if len(cvpoly) < 3:
            return None
    uvw = cvpoly @ K.T
    return np.clip(uvw[:, :2] / uvw[:, 2:3], -16384.0, 16384.0)
