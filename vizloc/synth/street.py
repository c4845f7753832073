"""A procedural textured street and a vectorised ray-cast camera for the generated demo drive.

The world
---------
A road centreline ``C(s)`` is built from its heading, ``θ(s) = θ0 + Σ_k A_k sin(2π s / λ_k + φ_k)``
(gentle curves, radius ≥ ~50 m, never looping), sampled every ``ds`` metres, with the left normal
``n(s) = (-sin θ, cos θ)``. Façade lines run at ``C(s) ± d_f n(s)`` on both sides. Each side is a
row of buildings of random width (8–22 m) and height (7–21 m); each building has its own colour,
floor height, window grid, ground-floor shop front or doors and cornice, so every place differs
while the structure (windows in rows) repeats, as in a real street. Poles (street lamps) and trees
stand on the pavement. The ground is a top-down orthophoto (asphalt, lane markings, zebra
crossings, patches, pavement), drawn with OpenCV; the sky is a panorama with clouds. The
textures are painted by :mod:`vizloc.synth.textures`.

The camera
----------
A pinhole camera at height ``h`` with zero pitch and roll, yaw counter-clockwise from +x,
focal length ``f = (W / 2) / tan(hfov / 2)``. Column ``c`` casts the ground-plane ray
``o + t (fwd - x_c left)``, ``x_c = (c - c_x) / f``, whose parameter ``t`` is the depth. Per frame,
all columns are intersected with all façade segments within the view range at once
(2-D cross products, ``(W, S)`` arrays), then with the poles and trees (``(W, P)``: distance
from each trunk axis to each ray). Row ``r`` at depth ``z`` sees height ``y = h - v_r z``,
``v_r = (r - c_y) / f``: façade where ``0 ≤ y ≤ H_building``, ground (depth ``h / v_r``) below,
sky above. Textures are sampled with ``cv2.remap`` (one call each for façades, ground, sky);
far façade columns sample a 4× smaller copy of the atlas (a two-level mip map), and distance
haze ``1 - exp(-z / 180 m)`` is blended in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from vizloc.synth.textures import (
    FACADE_PX_PER_M,
    GROUND_PX_PER_M,
    MAX_BUILDING_M,
    SKY_ELEV_RAD,
    SKY_H,
    SKY_W,
    facade_strip,
    ground_image,
    noise,
    sky,
)

HAZE_M = 180.0
_MIP = 4


@dataclass(frozen=True)
class StreetShape:
    """Geometry of the generated street (metres)."""

    road_half_width_m: float = 6.5
    facade_offset_m: float = 10.0
    ds_m: float = 0.5
    view_range_m: float = 120.0


@dataclass(frozen=True)
class Street:
    """The generated world: geometry arrays and texture atlases (two light variants each).

    ``s_m (M,)``, ``xy_m (M, 2)``, ``heading_rad (M,)``: the centreline samples.
    ``facade_xy_m (2, M, 2)`` / ``facade_u_m (2, M)``: left (0) and right (1) façade lines and
    their own arc length. ``edges_u_m[k] (B_k + 1,)``, ``heights_m[k] (B_k,)``: buildings.
    ``obj_*``: poles and trees ``(P,)``. Atlases: ``facade_atlas[v]`` ``(Ha, Wa, 3)`` with, top to
    bottom, left full-res, right full-res, left /4, right /4; ``ground[v]`` ``(Hg, Wg, 3)`` with
    ``ground_origin_m = (x_min, y_max)``; ``sky[v]`` ``(Hs, Ws + 1, 3)``; ``v`` = 0 map, 1 query.
    """

    shape: StreetShape
    s_m: np.ndarray
    xy_m: np.ndarray
    heading_rad: np.ndarray
    facade_xy_m: np.ndarray
    facade_u_m: np.ndarray
    edges_u_m: tuple[np.ndarray, np.ndarray]
    heights_m: tuple[np.ndarray, np.ndarray]
    obj_xy_m: np.ndarray
    obj_s_m: np.ndarray
    obj_is_tree: np.ndarray
    obj_trunk_r_m: np.ndarray
    obj_trunk_h_m: np.ndarray
    obj_crown_r_m: np.ndarray
    obj_crown_z_m: np.ndarray
    obj_bgr: np.ndarray
    facade_atlas: tuple[np.ndarray, np.ndarray]
    ground: tuple[np.ndarray, np.ndarray]
    ground_origin_m: tuple[float, float]
    sky: tuple[np.ndarray, np.ndarray]
    leaf_noise: np.ndarray

    def pose_at(self, s_m: np.ndarray, d_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position ``(N, 2)`` and road heading ``(N,)`` at arc length ``s`` and lateral ``d``."""
        s = np.asarray(s_m, dtype=np.float64)
        x = np.interp(s, self.s_m, self.xy_m[:, 0])
        y = np.interp(s, self.s_m, self.xy_m[:, 1])
        th = np.interp(s, self.s_m, self.heading_rad)
        d = np.asarray(d_m, dtype=np.float64)
        return np.stack([x - d * np.sin(th), y + d * np.cos(th)], axis=-1), th


# --------------------------------------------------------------------------- street
def build_street(
    rng: np.random.Generator, length_m: float, shape: StreetShape, shadow_strength: float
) -> Street:
    """Generate a street whose centreline covers ``[-30 m, length_m + view range + 20 m]``."""
    s = np.arange(-30.0, length_m + shape.view_range_m + 20.0, shape.ds_m)
    th0 = rng.uniform(-math.pi, math.pi)
    amp = rng.uniform([0.25, 0.12], [0.5, 0.25])
    lam = rng.uniform([220.0, 90.0], [320.0, 140.0])
    phase = rng.uniform(0, 2 * math.pi, 2)
    heading = th0 + (
        amp[:, None] * np.sin(2 * math.pi * s[None] / lam[:, None] + phase[:, None])
    ).sum(0)
    heading -= heading[np.searchsorted(s, 0.0)] - th0
    step = np.stack([np.cos(heading), np.sin(heading)], 1) * shape.ds_m
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(step[:-1], 0)])
    xy -= xy[np.searchsorted(s, 0.0)]  # the route starts at the local origin
    normal = np.stack([-np.sin(heading), np.cos(heading)], 1)
    facade = np.stack([xy + shape.facade_offset_m * normal, xy - shape.facade_offset_m * normal])
    seg = np.hypot(*np.diff(facade, axis=1).transpose(2, 0, 1))
    u = np.concatenate([np.zeros((2, 1)), np.cumsum(seg, 1)], 1)
    strips, edges, heights = [], [], []
    for k in range(2):
        img, e, hts = facade_strip(rng, float(u[k, -1]) + 1.0)
        strips.append(img)
        edges.append(e)
        heights.append(hts)
    wa = max(im.shape[1] for im in strips)
    full = [np.pad(im, ((0, 0), (0, wa - im.shape[1]), (0, 0)), mode="edge") for im in strips]
    small = [
        cv2.resize(im, (wa // _MIP, im.shape[0] // _MIP), interpolation=cv2.INTER_AREA)
        for im in full
    ]
    small = [np.pad(im, ((0, 0), (0, wa - im.shape[1]), (0, 0)), mode="edge") for im in small]
    atlas = np.concatenate(full + small, axis=0)
    # query light: sun from the left — left façades in shade
    rows = full[0].shape[0]
    q_atlas = atlas.copy()
    dim = 1.0 - shadow_strength
    for a, b in ((0, rows), (2 * rows, 2 * rows + small[0].shape[0])):
        q_atlas[a:b] = cv2.convertScaleAbs(q_atlas[a:b], alpha=dim)
    ground, origin, to_px = ground_image(
        rng, shape.road_half_width_m, shape.facade_offset_m, xy, heading, s
    )
    q_ground: np.ndarray = ground.copy()
    if shadow_strength > 0:  # shadow band cast by the left buildings, width ∝ their height
        k_b = np.clip(np.searchsorted(edges[0], u[0], side="right") - 1, 0, len(heights[0]) - 1)
        width_m = 0.45 * heights[0][k_b]
        n_px = np.stack([-np.sin(heading), -np.cos(heading)], 1) * GROUND_PX_PER_M
        outer = to_px + shape.facade_offset_m * n_px
        inner = to_px + (shape.facade_offset_m - width_m)[:, None] * n_px
        mask = np.zeros(ground.shape[:2], np.uint8)
        for a in range(0, len(s) - 1, 200):  # polygon strips of 100 m
            b = min(a + 201, len(s))
            poly = np.concatenate([outer[a:b], inner[a:b][::-1]])
            cv2.fillPoly(mask, [np.round(poly * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
        soft = cv2.GaussianBlur(mask, (0, 0), 2.0)
        for r in range(0, len(soft), 256):  # ground · (1 - strength · mask), in row blocks
            lit = 1.0 - (shadow_strength / 255.0) * soft[r : r + 256].astype(np.float32)
            q_ground[r : r + 256] = np.clip(ground[r : r + 256] * lit[..., None], 0, 255)
    # poles and trees on both pavements
    obj_s, obj_d = [], []
    for side in (1.0, -1.0):
        pos = rng.uniform(0, 10)
        while pos < s[-1]:
            obj_s.append(pos)
            obj_d.append(side * (shape.road_half_width_m + rng.uniform(0.8, 1.6)))
            pos += rng.uniform(9.0, 30.0)
    obj_s_a = np.asarray(obj_s)
    p = len(obj_s_a)
    is_tree = rng.random(p) < 0.55
    ox = np.interp(obj_s_a, s, xy[:, 0]) - np.asarray(obj_d) * np.sin(
        np.interp(obj_s_a, s, heading)
    )
    oy = np.interp(obj_s_a, s, xy[:, 1]) + np.asarray(obj_d) * np.cos(
        np.interp(obj_s_a, s, heading)
    )
    trunk_h = np.where(is_tree, rng.uniform(2.0, 3.2, p), rng.uniform(5.5, 8.0, p))
    crown_r = np.where(is_tree, rng.uniform(1.3, 2.6, p), 0.0)
    tree_bgr = np.stack(
        [rng.uniform(30, 70, p), rng.uniform(90, 150, p), rng.uniform(40, 90, p)], 1
    )
    pole_bgr = np.tile(rng.uniform(80, 140, (p, 1)), (1, 3))
    return Street(
        shape=shape,
        s_m=s,
        xy_m=xy,
        heading_rad=heading,
        facade_xy_m=facade,
        facade_u_m=u,
        edges_u_m=(edges[0], edges[1]),
        heights_m=(heights[0], heights[1]),
        obj_xy_m=np.stack([ox, oy], 1),
        obj_s_m=obj_s_a,
        obj_is_tree=is_tree,
        obj_trunk_r_m=np.where(is_tree, rng.uniform(0.15, 0.3, p), 0.11),
        obj_trunk_h_m=trunk_h,
        obj_crown_r_m=crown_r,
        obj_crown_z_m=trunk_h + 0.8 * crown_r,
        obj_bgr=np.where(is_tree[:, None], tree_bgr, pole_bgr).astype(np.float32),
        facade_atlas=(atlas, q_atlas),
        ground=(ground, q_ground),
        ground_origin_m=origin,
        sky=(sky(rng, False), sky(rng, True)),
        leaf_noise=(0.6 + 0.5 * (noise(rng, 64, 64, 3) * 0.5 + 0.5)).astype(np.float32),
    )


# --------------------------------------------------------------------------- camera
@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics: ``x_c (W,)`` = (c - c_x) / f, ``v_r (H,)`` = (r - c_y) / f."""

    width_px: int
    height_px: int
    hfov_rad: float

    @property
    def focal_px(self) -> float:
        return (self.width_px / 2) / math.tan(self.hfov_rad / 2)

    @property
    def x_c(self) -> np.ndarray:
        return ((np.arange(self.width_px) - (self.width_px - 1) / 2) / self.focal_px).astype(
            np.float32
        )

    @property
    def v_r(self) -> np.ndarray:
        return ((np.arange(self.height_px) - (self.height_px - 1) / 2) / self.focal_px).astype(
            np.float32
        )


_HAZE_BGR = (np.array([215, 210, 205], np.float32), np.array([150, 160, 190], np.float32))
_FACADE_STRIDE = 4  # façade segments for ray casting every 4 samples (2 m): < 1 cm chord error


class StreetRenderer:
    """Renders views of one :class:`Street` through one :class:`Camera` (per-camera arrays cached)."""

    def __init__(self, street: Street, camera: Camera) -> None:
        self.st, self.cam = street, camera
        self.x_c, self.v_r = camera.x_c, camera.v_r
        h, w = camera.height_px, camera.width_px
        self.r0 = int(np.searchsorted(self.v_r, 1e-6))  # first row below the horizon
        self.zg = (1.0 / self.v_r[self.r0 :]).astype(np.float32)  # ground depth per metre of height
        self.cols = np.arange(w)
        self.haze = [np.broadcast_to(c.astype(np.uint8), (h, w, 3)).copy() for c in _HAZE_BGR]
        el = np.arctan(-self.v_r[: self.r0])
        sy = (np.clip(1.0 - el / SKY_ELEV_RAD, 0, 1) * (SKY_H - 1)).astype(np.float32)
        self.sky_y = np.broadcast_to(sy[:, None], (self.r0, w)).copy()
        self.sky_az = np.arctan(self.x_c).astype(np.float64)

    def render(
        self, x_m: float, y_m: float, yaw_rad: float, s_m: float, height_m: float, variant: int
    ) -> np.ndarray:
        """The view ``(H, W, 3)`` uint8 BGR from ``(x, y, yaw)`` at arc length ``s_m``."""
        st = self.st
        xc, vr, r0 = self.x_c, self.v_r, self.r0
        h, w = self.cam.height_px, self.cam.width_px
        o = np.array([x_m, y_m], np.float32)
        fwd = np.array([math.cos(yaw_rad), math.sin(yaw_rad)], np.float32)
        left = np.array([-math.sin(yaw_rad), math.cos(yaw_rad)], np.float32)
        d = fwd[None, :] - xc[:, None] * left[None, :]  # (W, 2) rays, forward component 1
        z, u, sd, hb = self._facades(o, d, s_m)
        # ---- per pixel: the façade plane at depth z shows height y = h - v_r z
        y = height_m - vr[:, None] * z[None, :]  # (H, W)
        fac = (y >= 0) & (y <= hb[None, :])
        ppm = FACADE_PX_PER_M
        rows_full = MAX_BUILDING_M * ppm
        far = z > 35.0  # a screen pixel spans > 1 texel here: sample the /4 level
        scale = np.where(far, 1.0 / _MIP, 1.0).astype(np.float32)
        row0 = (np.where(far, 2 * rows_full, 0.0) + sd * rows_full * scale - 0.5).astype(np.float32)
        mx = np.empty((h, w), np.float32)
        mx[:] = (u * ppm * scale).astype(np.float32)[None, :]
        my = row0[None, :] + (MAX_BUILDING_M - y) * (ppm * scale)[None, :]
        img = cv2.remap(
            st.facade_atlas[variant], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        wz = (1.0 - np.exp(-z / HAZE_M)).astype(np.float32)
        haze_w = np.empty((h, w), np.float32)
        haze_w[:] = wz[None, :]
        # ---- ground below the horizon, in front of the façades
        if r0 < h:
            zg = self.zg * np.float32(height_m)  # (Hb,)
            gnd = ~fac[r0:] & (y[r0:] < 0)
            gx = (o[0] - st.ground_origin_m[0] + zg[:, None] * d[None, :, 0]) * GROUND_PX_PER_M
            gy = (st.ground_origin_m[1] - o[1] - zg[:, None] * d[None, :, 1]) * GROUND_PX_PER_M
            g = cv2.remap(
                st.ground[variant], gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
            )
            np.copyto(img[r0:], g, where=gnd[..., None])
            wg = (1.0 - np.exp(-zg / HAZE_M)).astype(np.float32)
            np.copyto(haze_w[r0:], np.broadcast_to(wg[:, None], gnd.shape), where=gnd)
        # ---- sky above the buildings
        if r0 > 0:
            sky = ~fac[:r0]
            az = ((yaw_rad - self.sky_az) % (2 * math.pi)) * (SKY_W / (2 * math.pi))
            sx = np.empty((r0, w), np.float32)
            sx[:] = az.astype(np.float32)[None, :]
            sk = cv2.remap(
                st.sky[variant], sx, self.sky_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
            )
            np.copyto(img[:r0], sk, where=sky[..., None])
            haze_w[:r0][sky] = 0.0
        self._objects(img, haze_w, o, d, z, s_m, height_m)
        return cv2.blendLinear(img, self.haze[variant], 1.0 - haze_w, haze_w)

    def _facades(self, o: np.ndarray, d: np.ndarray, s_m: float) -> tuple[np.ndarray, ...]:
        """Nearest façade hit per column: depth ``z``, façade arc length ``u``, side, building height."""
        st, sh, w = self.st, self.st.shape, self.cam.width_px
        m = len(st.s_m)
        k = _FACADE_STRIDE
        i0 = int(np.clip((s_m - 25.0 - st.s_m[0]) / sh.ds_m, 0, m - 1 - k))
        i1 = int(np.clip((s_m + sh.view_range_m - st.s_m[0]) / sh.ds_m, i0 + k, m - 1))
        i1 = i0 + ((i1 - i0) // k) * k
        pa = st.facade_xy_m[:, i0:i1:k].astype(np.float32)
        pb = st.facade_xy_m[:, i0 + k : i1 + k : k].astype(np.float32)
        a, e = pa.reshape(-1, 2), (pb - pa).reshape(-1, 2)  # (S, 2)
        u0 = st.facade_u_m[:, i0:i1:k].reshape(-1)
        seg_u = (st.facade_u_m[:, i0 + k : i1 + k : k] - st.facade_u_m[:, i0:i1:k]).reshape(-1)
        side = np.repeat(np.arange(2), pa.shape[1])
        wv = a - o
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / (d[:, :1] * e[None, :, 1] - d[:, 1:] * e[None, :, 0])  # (W, S)
            t = (wv[:, 0] * e[:, 1] - wv[:, 1] * e[:, 0])[None, :] * inv
            lam = (wv[None, :, 0] * d[:, 1:] - wv[None, :, 1] * d[:, :1]) * inv
            t[~((t > 0.2) & (lam >= 0.0) & (lam <= 1.0))] = np.inf
        j = np.argmin(t, axis=1)
        z = t[self.cols, j]
        hit = np.isfinite(z)
        u = u0[j] + np.where(hit, lam[self.cols, j], 0.0) * seg_u[j]
        sd = side[j]
        hb = np.zeros(w, np.float32)
        for s in (0, 1):
            sel = (sd == s) & hit
            idx = np.searchsorted(st.edges_u_m[s], u[sel], side="right") - 1
            hb[sel] = st.heights_m[s][np.clip(idx, 0, len(st.heights_m[s]) - 1)]
        return np.where(hit, z, np.float32(1e4)).astype(np.float32), u, sd.astype(np.float32), hb

    def _objects(
        self,
        img: np.ndarray,
        haze_w: np.ndarray,
        o: np.ndarray,
        d: np.ndarray,
        z: np.ndarray,
        s_m: float,
        height_m: float,
    ) -> None:
        """Draw poles and trees in place: the nearest trunk/crown footprint per column."""
        st, sh, vr = self.st, self.st.shape, self.v_r
        lo, hi = np.searchsorted(st.obj_s_m, [s_m - 5.0, s_m + sh.view_range_m])
        if hi <= lo:
            return
        q = (st.obj_xy_m[lo:hi] - o).astype(np.float32)  # (P, 2)
        dd = (d**2).sum(1)  # (W,)
        t_o = (d @ q.T) / dd[:, None]  # (W, P) depth of the closest approach
        perp = (d[:, :1] * q[None, :, 1] - d[:, 1:] * q[None, :, 0]) / np.sqrt(dd)[:, None]
        foot = np.maximum(st.obj_trunk_r_m[lo:hi], st.obj_crown_r_m[lo:hi])
        ok = (np.abs(perp) < foot[None, :]) & (t_o > 0.5) & (t_o < z[:, None])
        t_hit = np.where(ok, t_o, np.inf)
        jo = np.argmin(t_hit, axis=1)
        zo = t_hit[self.cols, jo]
        oc = np.flatnonzero(np.isfinite(zo))
        if not oc.size:
            return
        k = lo + jo[oc]
        zc = zo[oc]
        p_m = perp[oc, jo[oc]]
        tree = st.obj_is_tree[k]
        yo = height_m - vr[:, None] * zc[None, :]  # (H, C)
        trunk_r, trunk_h = st.obj_trunk_r_m[k], st.obj_trunk_h_m[k]
        trunk = (np.abs(p_m) < trunk_r)[None, :] & (yo >= 0) & (yo <= trunk_h[None, :])
        ext = np.sqrt(np.maximum(st.obj_crown_r_m[k] ** 2 - p_m**2, 0.0)) * 1.15
        crown = np.abs(yo - st.obj_crown_z_m[k][None, :]) < ext[None, :]
        lamp = (~tree & (np.abs(p_m) < 0.3))[None, :] & (np.abs(yo - trunk_h[None, :]) < 0.18)
        roundness = np.sqrt(np.clip(1.0 - (p_m / np.maximum(trunk_r, 1e-3)) ** 2, 0.0, 1.0))
        bark = np.where(tree[:, None], np.array([40, 60, 85], np.float32), st.obj_bgr[k])
        trunk_bgr = bark * (0.55 + 0.45 * roundness)[:, None]
        li = (
            np.floor(yo * 9).astype(np.int64) % 64,
            (np.floor((p_m + 3.0) * 9).astype(np.int64) % 64)[None, :],
        )
        leaf = st.obj_bgr[k][None, :, :] * st.leaf_noise[li][..., None]
        sub = img[:, oc].astype(np.float32)
        sub = np.where(crown[..., None], leaf, sub)
        sub = np.where((trunk & ~crown)[..., None], trunk_bgr[None, :, :], sub)
        sub = np.where(lamp[..., None], np.float32(60.0), sub)
        img[:, oc] = sub.astype(np.uint8)
        drawn = crown | trunk | lamp
        hz = haze_w[:, oc]
        np.copyto(
            hz,
            np.broadcast_to((1.0 - np.exp(-zc / HAZE_M))[None, :].astype(np.float32), hz.shape),
            where=drawn,
        )
        haze_w[:, oc] = hz
