"""A numpy + OpenCV rasteriser of the six camera views of the synthetic world.

The world is flat (z = 0) and the cameras are level, so the horizon of every camera is the
row ``cy``: the background (sky gradient above, ground below) is precomputed once per
camera. Each frame then draws, per camera:

1. ground layers in a fixed order (sidewalks, road surface, junction surface, kerb lines,
   lane dividers, centre lines, zebra stripes, stop lines): all coplanar, so the layer
   order is the correct visibility; one ``cv2.fillPoly`` call per layer;
2. 3D boxes (agents, buildings, signal poles/heads) far to near (painter's algorithm by
   camera depth of the box centre), only their front faces, shaded by a per-scene sun.

Every polygon is clipped against the near plane z = 0.1 m in camera coordinates
(Sutherland-Hodgman) before projection, so geometry behind a camera is never drawn and
geometry straddling it is cut, not dropped. Rendering happens directly at the model's
resolution with the intrinsics :mod:`prismad.preprocess` produces, so no 1600x900
image is ever drawn for training.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from prismad.data.roads import LANE_WIDTH, Network, Path

NEAR = 0.1
SHIFT = 3  # fixed-point bits for cv2.fillPoly (sub-pixel vertices)
_SCALE = float(1 << SHIFT)
GROUND_RANGE = 95.0  # metres of ground geometry drawn around the ego
BOX_RANGE = 90.0
CHUNK = 4.0  # metres per road-strip quad

# box faces as corner indices (corners: bottom 0-3 counter-clockwise from front-left, top 4-7)
_FACES = np.array([[0, 1, 2, 3], [4, 7, 6, 5], [0, 4, 5, 1], [1, 5, 6, 2], [2, 6, 7, 3], [3, 7, 4, 0]])
# outward normals in the box frame for the faces above: bottom, top, front(+x)... see _box_corners
_FACE_NORMALS = np.array([[0, 0, -1], [0, 0, 1], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [1, 0, 0]], float)


def _box_corners(xy, lwh, yaw, z0=None) -> np.ndarray:
    """(B, 8, 3) corners: bottom ring (+l+w, -l+w, -l-w, +l-w), then the same ring on top."""
    xy, lwh, yaw = np.asarray(xy, float), np.asarray(lwh, float), np.asarray(yaw, float)
    hl, hw = lwh[:, 0] / 2, lwh[:, 1] / 2
    lx = np.stack([hl, -hl, -hl, hl], 1)
    ly = np.stack([hw, hw, -hw, -hw], 1)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = xy[:, 0:1] + c * lx - s * ly
    y = xy[:, 1:2] + s * lx + c * ly
    zb = np.zeros_like(x) if z0 is None else np.broadcast_to(np.asarray(z0, float)[:, None], x.shape)
    zt = zb + lwh[:, 2:3]
    return np.concatenate([np.stack([x, y, zb], -1), np.stack([x, y, zt], -1)], 1)


def _strip_quads(left: np.ndarray, right: np.ndarray, step_pts: int) -> np.ndarray:
    """Quads between two matched polylines, every ``step_pts`` samples: (P, 4, 2)."""
    idx = np.arange(0, len(left), step_pts)
    if idx[-1] != len(left) - 1:
        idx = np.append(idx, len(left) - 1)
    a, b = idx[:-1], idx[1:]
    return np.stack([left[a], left[b], right[b], right[a]], 1)


def _dashes(path: Path, offset: float, width: float, on: float, off: float) -> np.ndarray:
    """Quads of a (dashed when ``off`` > 0) line of ``width`` at ``offset`` from ``path``."""
    line = path.offset(offset)
    period = on + off
    starts = np.arange(0.0, line.length - 0.5, period if off > 0 else CHUNK)
    ends = np.minimum(starts + (on if off > 0 else CHUNK), line.length)
    x0, y0, h0 = line.pose(starts)
    x1, y1, h1 = line.pose(ends)
    n0 = np.stack([-np.sin(h0), np.cos(h0)], -1) * width / 2
    n1 = np.stack([-np.sin(h1), np.cos(h1)], -1) * width / 2
    p0, p1 = np.stack([x0, y0], -1), np.stack([x1, y1], -1)
    return np.stack([p0 + n0, p1 + n1, p1 - n1, p0 - n0], 1)


def _scale_color(c, app) -> tuple:
    b, t = app["brightness"], app["tint"]
    return tuple(int(np.clip(v * b * t[i], 0, 255)) for i, v in enumerate(c))


class StaticWorld:
    """Ground layers and static boxes of one network, in world coordinates (built once)."""

    def __init__(self, net: Network, appearance: dict, rng: np.random.Generator):
        app = appearance
        self.app = app
        col = lambda k: _scale_color(app[k], app)  # noqa: E731
        sidewalks, road, kerb_lines, dividers, centres = [], [], [], [], []
        step_pts = max(1, int(round(CHUNK / 0.5)))
        for road_ in net.roads:
            ref = road_.ref
            right = ref.offset(-road_.half_right).xy
            left = ref.offset(road_.half_left).xy
            road.append(_strip_quads(left, right, step_pts))
            sidewalks.append(_strip_quads(ref.offset(-road_.half_right - 3.0).xy, right, step_pts))
            sidewalks.append(_strip_quads(left, ref.offset(road_.half_left + 3.0).xy, step_pts))
            kerb_lines.append(_dashes(ref, -road_.half_right + 0.25, 0.15, 0, 0))
            kerb_lines.append(_dashes(ref, road_.half_left - 0.25, 0.15, 0, 0))
            trim = Path(ref.xy[ref.s >= road_.start_trim]) if road_.start_trim > 0 else ref
            if road_.n_in > 0 and road_.n_out > 0:
                centres.append(_dashes(trim, 0.12, 0.12, 0, 0))
                centres.append(_dashes(trim, -0.12, 0.12, 0, 0))
            for i in range(1, road_.n_out):
                dividers.append(_dashes(trim, -i * LANE_WIDTH, 0.15, 3.0, 6.0))
            for i in range(1, road_.n_in):
                dividers.append(_dashes(trim, i * LANE_WIDTH, 0.15, 3.0, 6.0))
        zebra = []
        for c in net.crossings:
            p = c.polygon  # right0, right1, left1, left0
            across = p[3] - p[0]
            width = float(np.linalg.norm(across))
            n = max(1, int(width / 1.0))
            for k in range(n):
                t0, t1 = (k + 0.25) / n, (k + 0.75) / n
                zebra.append(np.array([p[0] + t0 * across, p[1] + t0 * across,
                                       p[1] + t1 * across, p[0] + t1 * across]))
        zebra_arr = np.array(zebra).reshape(-1, 4, 2)
        stops = np.array(net.stop_lines).reshape(-1, 4, 2)
        cat = lambda xs: np.concatenate(xs) if xs else np.zeros((0, 4, 2))  # noqa: E731
        # (colour, quads (P,4,2)) in drawing order; the junction surface is a polygon layer
        self.layers = [
            (col("sidewalk"), cat(sidewalks)),
            (col("road"), cat(road)),
            (col("marking"), cat(kerb_lines)),
            (col("marking"), cat(dividers)),
            (col("centre"), cat(centres)),
            (col("marking"), zebra_arr),
            (col("marking"), stops),
        ]
        self.junction_poly = None if net.junction is None else net.junction.polygon
        self.layer_centres = [q.mean(1) if len(q) else np.zeros((0, 2)) for _, q in self.layers]
        self.layer_radius = [np.linalg.norm(q - q.mean(1, keepdims=True), axis=-1).max(1) if len(q)
                             else np.zeros(0) for _, q in self.layers]
        self._build_static_boxes(net, rng)

    def _build_static_boxes(self, net: Network, rng) -> None:
        """Buildings along the roads and signal poles/heads at the junction."""
        xy, lwh, yaw, z0, color = [], [], [], [], []
        refs = np.concatenate([r.ref.xy[::4] for r in net.roads] + [np.zeros((0, 2))])
        half = np.concatenate([np.full(len(r.ref.xy[::4]), max(r.half_left, r.half_right))
                               for r in net.roads] + [np.zeros(0)])
        for road in net.roads:
            for side in (-1.0, 1.0):
                s = float(rng.uniform(20.0, 40.0))
                while s < road.ref.length - 10.0:
                    l, w, h = rng.uniform(8, 22), rng.uniform(8, 16), rng.uniform(5, 22)
                    edge = road.half_left if side > 0 else road.half_right
                    off = side * (edge + 4.5 + w / 2 + rng.uniform(0.0, 6.0))
                    x, y, hd = road.ref.pose(s + l / 2)
                    p = np.array([x, y]) + off * np.array([-math.sin(hd), math.cos(hd)])
                    d = np.linalg.norm(refs - p, axis=1) - half
                    if d.min() > max(l, w) / 2 + 3.5 and rng.random() < 0.75:
                        xy.append(p), lwh.append((l, w, h)), yaw.append(float(hd)), z0.append(0.0)
                        g = int(rng.integers(110, 200))
                        tint = rng.integers(-25, 26, 3)
                        color.append(tuple(int(np.clip(g + t, 0, 255)) for t in tint))
                    s += l + float(rng.uniform(3.0, 25.0))
        self.signal_heads = []  # (box index, arm, movement) coloured per frame
        if net.junction is not None:
            for arm in range(4):
                road = net.roads[arm]
                s = road.start_trim + 0.5
                x, y, hd = road.ref.pose(s)
                nrm = np.array([-math.sin(hd), math.cos(hd)])
                p = np.array([x, y]) + (road.half_left + 0.8) * nrm  # right kerb of inbound traffic
                face = float(hd)  # heads face the inbound traffic (which travels along -hd)
                xy.append(p), lwh.append((0.25, 0.25, 4.6)), yaw.append(face), z0.append(0.0)
                color.append((60, 60, 60))
                for k, turn in enumerate(("straight", "left")):
                    q = p - (0.0 + 0.55 * k) * nrm
                    xy.append(q), lwh.append((0.35, 0.45, 0.9)), yaw.append(face), z0.append(3.6)
                    color.append((40, 40, 40))
                    self.signal_heads.append((len(xy) - 1, arm, turn))
        self.box_xy = np.array(xy).reshape(-1, 2)
        self.box_lwh = np.array(lwh, float).reshape(-1, 3)
        self.box_yaw = np.array(yaw, float)
        self.box_z0 = np.array(z0, float)
        self.box_color = list(color)


class Renderer:
    """Draws the six views of a scene at one resolution and calibration."""

    def __init__(self, static: StaticWorld, intrinsics: np.ndarray, cam2ego: np.ndarray,
                 height: int, width: int):
        self.static = static
        self.k = np.asarray(intrinsics, np.float64)
        self.cam2ego = np.asarray(cam2ego, np.float64)
        self.ego2cam = np.linalg.inv(self.cam2ego)
        self.h, self.w = int(height), int(width)
        app = static.app
        self.backgrounds = [self._background(k) for k in self.k]
        nrng = np.random.default_rng(app["noise_seed"])
        pad = 16
        noise = (nrng.normal(0.0, app["noise"], (len(self.k), self.h + pad, self.w + pad, 1))
                 .round().clip(-20, 20))
        noise = np.repeat(noise, 3, axis=-1)  # grey (luminance) sensor noise
        self.noise_pos = np.maximum(noise, 0).astype(np.uint8)
        self.noise_neg = np.maximum(-noise, 0).astype(np.uint8)
        self.pad = pad
        sun = np.asarray(app["sun"], float)
        self.sun = sun / np.linalg.norm(sun)
        self.ambient = app["ambient"]
        self.light = lambda c: _scale_color(c, app)  # noqa: E731

    def _background(self, k: np.ndarray) -> np.ndarray:
        app = self.static.app
        h, w = self.h, self.w
        cy = float(k[1, 2])
        img = np.empty((h, w, 3), np.float32)
        rows = np.arange(h, dtype=np.float32)[:, None]
        top, hor = np.array(app["sky_top"], np.float32), np.array(app["sky_horizon"], np.float32)
        t = np.clip((rows - (cy - 0.6 * k[1, 1])) / max(0.6 * k[1, 1], 1.0), 0, 1)
        sky = top + (hor - top) * t
        g = np.array(app["ground"], np.float32)
        gt = np.clip((rows - cy) / max(0.5 * k[1, 1], 1.0), 0, 1)
        ground = g * (0.8 + 0.2 * gt)
        img[:] = np.where(rows < cy, sky, ground)[:, None, :]
        b, tint = app["brightness"], np.array(app["tint"], np.float32)
        return np.clip(img * b * tint, 0, 255).astype(np.uint8)

    # -- projection -------------------------------------------------------------------
    def _project_polys(self, pts_cam: np.ndarray, k: np.ndarray) -> list[np.ndarray]:
        """(P, N, 3) camera-frame polygons -> list of fixed-point int32 image polygons."""
        if len(pts_cam) == 0:
            return []
        uv, ok = self._project_batch(pts_cam, k)
        return list(uv[ok])

    def _project_batch(self, pts_cam: np.ndarray, k: np.ndarray):
        """Near-clip and project (P, N, 3) polygons at once.

        Returns fixed-point vertices (P, M, 2) int32 (clipped polygons padded by repeating
        their last vertex, which ``fillPoly`` ignores) and a mask of the polygons that are
        (partly) in front of the camera and overlap the image.
        """
        z = pts_cam[..., 2]
        inside = z >= NEAR
        front = inside.all(1)
        if not front.all():
            part = inside.any(1) & ~front
            if part.any():
                clipped = clip_near_batch(pts_cam[part])
                n = pts_cam.shape[1]
                full = np.concatenate([pts_cam, np.repeat(pts_cam[:, -1:], clipped.shape[1] - n, 1)], 1)
                full[part] = clipped
                pts_cam = full
                front = front | part
        zc = np.maximum(pts_cam[..., 2], NEAR)
        u = k[0, 0] * pts_cam[..., 0] / zc + k[0, 2]
        v = k[1, 1] * pts_cam[..., 1] / zc + k[1, 2]
        ok = front & ~((u < 0).all(1) | (u > self.w).all(1) | (v < 0).all(1) | (v > self.h).all(1))
        uv = np.clip(np.stack([u, v], -1) * _SCALE, -1e8, 1e8).astype(np.int32)
        return uv, ok

    def render(self, ego2world: np.ndarray, boxes: dict, signal_state=None, frame_seed: int = 0) -> np.ndarray:
        """Six views [6, H, W, 3] uint8 of the world seen from ``ego2world``.

        ``boxes``: dict with ``xy`` [B,2] centres, ``lwh`` [B,3], ``yaw`` [B], ``color`` (B RGB
        tuples), optional ``z0`` [B] base heights. ``signal_state(arm, turn) -> bool`` colours
        the signal heads.
        """
        st = self.static
        world2ego = np.linalg.inv(ego2world)
        ego_xy = ego2world[:2, 3]
        # ground layers near the ego, gathered into one array so each camera projects once
        quads, layer_of, layer_cols = [], [], []
        junction = None
        for li, ((color, q), cen, rad) in enumerate(zip(st.layers, st.layer_centres, st.layer_radius)):
            layer_cols.append(color)
            if len(q):
                keep = np.linalg.norm(cen - ego_xy, axis=1) - rad < GROUND_RANGE
                if keep.any():
                    quads.append(q[keep])
                    layer_of.append(np.full(int(keep.sum()), li))
        if st.junction_poly is not None and np.linalg.norm(st.junction_poly.mean(0) - ego_xy) < GROUND_RANGE + 30:
            junction = self._to_ego(st.junction_poly[None], world2ego)
        quads_e = self._to_ego(np.concatenate(quads), world2ego) if quads else np.zeros((0, 4, 3))
        layer_of = np.concatenate(layer_of) if layer_of else np.zeros(0, int)
        # boxes: dynamic + static, near the ego
        colors = list(boxes["color"]) + list(st.box_color)
        nd = len(boxes["xy"])
        if signal_state is not None:
            for idx, arm, turn in st.signal_heads:
                colors[nd + idx] = (40, 230, 70) if signal_state(arm, turn) else (235, 40, 30)
        keep, yaw, corners_e = self._near_boxes(ego2world, boxes)
        colors = [colors[i] for i in keep]
        # face shading from the world-frame normals and the sun
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        nx = _FACE_NORMALS[None, :, 0] * c - _FACE_NORMALS[None, :, 1] * s
        ny = _FACE_NORMALS[None, :, 0] * s + _FACE_NORMALS[None, :, 1] * c
        nz = np.broadcast_to(_FACE_NORMALS[None, :, 2], nx.shape)
        lam = np.clip(nx * self.sun[0] + ny * self.sun[1] + nz * self.sun[2], 0, 1)
        shade = self.ambient + (1.0 - self.ambient) * lam  # (B, 6)
        base_cols = np.array([self.light(cc) for cc in colors], float).reshape(-1, 3)

        rng = np.random.default_rng(frame_seed)
        offs = rng.integers(0, self.pad, size=(len(self.k), 2))
        out = np.empty((len(self.k), self.h, self.w, 3), np.uint8)
        for ci in range(len(self.k)):
            img = self.backgrounds[ci].copy()
            r, t = self.ego2cam[ci, :3, :3], self.ego2cam[ci, :3, 3]
            k = self.k[ci]
            if len(quads_e):
                uv, ok = self._project_batch(quads_e @ r.T + t, k)
                for li, color in enumerate(layer_cols):
                    sel = ok & (layer_of == li)
                    if sel.any():
                        cv2.fillPoly(img, list(uv[sel]), color, lineType=cv2.LINE_8, shift=SHIFT)
                    if li == 1 and junction is not None:  # junction surface over the road
                        polys = self._project_polys(junction @ r.T + t, k)
                        if polys:
                            cv2.fillPoly(img, polys, color, lineType=cv2.LINE_8, shift=SHIFT)
            if len(corners_e):
                self._draw_boxes(img, corners_e @ r.T + t, shade, base_cols, k)
            oy, ox = offs[ci]
            cv2.add(img, self.noise_pos[ci, oy:oy + self.h, ox:ox + self.w], dst=img)
            cv2.subtract(img, self.noise_neg[ci, oy:oy + self.h, ox:ox + self.w], dst=img)
            out[ci] = img
        return out

    @staticmethod
    def _to_ego(polys_xy: np.ndarray, world2ego: np.ndarray) -> np.ndarray:
        p = polys_xy @ world2ego[:2, :2].T + world2ego[:2, 3]
        return np.concatenate([p, np.zeros(p.shape[:-1] + (1,))], -1)

    def _box_faces(self, corners_c: np.ndarray, k):
        """The drawable front faces of boxes in camera coordinates, far to near: the indices
        into ``corners_c`` of the boxes in painting order, their projected faces (B, 6, M, 2)
        and which faces to fill (B, 6)."""
        vis_box = np.flatnonzero((corners_c[..., 2] > NEAR).any(1))
        if not len(vis_box):
            return vis_box, None, None
        corners_c = corners_c[vis_box]
        centre = corners_c.mean(1)
        faces = corners_c[:, _FACES]  # (B, 6, 4, 3)
        nb = len(faces)
        fc = faces.mean(2)
        normal = np.cross(faces[:, :, 3] - faces[:, :, 0], faces[:, :, 1] - faces[:, :, 0])
        flip = (normal * (fc - centre[:, None])).sum(-1) < 0
        normal = np.where(flip[..., None], -normal, normal)  # outward
        facing = (normal * fc).sum(-1) < 0  # the camera (origin) sees the face's front
        uv, ok = self._project_batch(faces.reshape(nb * 6, 4, 3), k)
        ok = ok.reshape(nb, 6) & facing
        uv = uv.reshape(nb, 6, uv.shape[1], 2)
        order = np.argsort(-np.einsum("bi,bi->b", centre, centre))  # far to near
        return vis_box[order], uv[order], ok[order]

    def _draw_boxes(self, img, corners_c: np.ndarray, shade, base_cols, k) -> None:
        """Front faces of every box, far to near (painter's algorithm), clipped and shaded."""
        idx, uv, ok = self._box_faces(corners_c, k)
        if not len(idx):
            return
        cols = np.clip(base_cols[idx, None, :] * shade[idx, :, None], 0, 255).astype(np.int64).tolist()
        for j in range(len(idx)):
            for f in np.flatnonzero(ok[j]):
                cv2.fillPoly(img, [uv[j, f]], cols[j][f], lineType=cv2.LINE_8, shift=SHIFT)

    def _near_boxes(self, ego2world: np.ndarray, boxes: dict):
        """``boxes`` (as :meth:`render` takes them) and the scene's static boxes within
        ``BOX_RANGE`` of the ego: their indices into the two lists concatenated, their world
        yaw and their corners in the ego frame (B, 8, 3)."""
        st = self.static
        nd = len(boxes["xy"])
        xy = np.concatenate([np.asarray(boxes["xy"], float).reshape(-1, 2), st.box_xy])
        lwh = np.concatenate([np.asarray(boxes["lwh"], float).reshape(-1, 3), st.box_lwh])
        yaw = np.concatenate([np.asarray(boxes["yaw"], float).reshape(-1), st.box_yaw])
        z0 = np.concatenate([np.asarray(boxes.get("z0", np.zeros(nd)), float).reshape(-1), st.box_z0])
        keep = np.flatnonzero(np.linalg.norm(xy - ego2world[:2, 3], axis=1) - 0.5 * lwh[:, :2].max(1) < BOX_RANGE)
        world2ego = np.linalg.inv(ego2world)
        corners_w = _box_corners(xy[keep], lwh[keep], yaw[keep], z0[keep])
        corners_e = (corners_w.reshape(-1, 3) @ world2ego[:3, :3].T + world2ego[:3, 3]).reshape(-1, 8, 3)
        return keep, yaw[keep], corners_e

    def box_pixels(self, ego2world: np.ndarray, boxes: dict) -> np.ndarray:
        """Pixels of each of ``boxes`` (as :meth:`render` takes them) left visible in the six
        views, summed over the cameras: the same boxes, clipping, culling and painting order
        as :meth:`render`, drawn as box ids, with the scene's static boxes (buildings, signal
        poles) as occluders. The synthetic world's analogue of the lidar points of a nuScenes
        box: a box with none is not observed (docs/ARCHITECTURE.md, "Observed boxes")."""
        nd = len(boxes["xy"])
        counts = np.zeros(nd, np.int64)
        if nd == 0:
            return counts
        keep, _, corners_e = self._near_boxes(ego2world, boxes)
        ids = np.empty((self.h, self.w), np.int32)
        for ci in range(len(self.k)):
            r, t = self.ego2cam[ci, :3, :3], self.ego2cam[ci, :3, 3]
            idx, uv, ok = self._box_faces(corners_e @ r.T + t, self.k[ci])
            if not len(idx):
                continue
            ids.fill(0)
            for j in range(len(idx)):
                for f in np.flatnonzero(ok[j]):
                    cv2.fillPoly(ids, [uv[j, f]], int(keep[idx[j]]) + 1, lineType=cv2.LINE_8, shift=SHIFT)
            counts += np.bincount(ids.ravel(), minlength=nd + 1)[1:nd + 1]
        return counts


def clip_near_batch(polys: np.ndarray, near: float = NEAR) -> np.ndarray:
    """Vectorised Sutherland-Hodgman clip of (P, N, 3) polygons to z >= near.

    Each edge contributes its start vertex (if inside) and its crossing point (if it crosses
    the plane); the surviving vertices are compacted to the front and the tail is padded
    with the last one: (P, 2N, 3). Every input polygon must have a vertex inside.
    """
    a = polys
    b = np.roll(polys, -1, axis=1)
    ina, inb = a[..., 2] >= near, b[..., 2] >= near
    t = (near - a[..., 2]) / np.where(ina != inb, b[..., 2] - a[..., 2], 1.0)
    x = a + t[..., None] * (b - a)
    pts = np.stack([a, x], 2).reshape(len(polys), -1, 3)  # (P, 2N, 3)
    keep = np.stack([ina, ina != inb], 2).reshape(len(polys), -1)
    order = np.argsort(~keep, axis=1, kind="stable")
    pts = np.take_along_axis(pts, order[..., None], axis=1)
    count = keep.sum(1)
    slot = np.arange(pts.shape[1])[None]
    last = np.take_along_axis(pts, np.maximum(count - 1, 0)[:, None, None].repeat(3, 2), axis=1)
    return np.where((slot < count[:, None])[..., None], pts, last)


def scene_boxes(scene, sample: int) -> dict:
    """Render-ready boxes of a recorded scene's actors at ``sample`` (the ego excluded), with
    ``ids``, each box's actor index in ``scene.agents`` (the ground truth's instance id)."""
    tr = scene.tracks[sample]
    sel = [i for i, a in enumerate(scene.agents) if tr[i, 4] > 0 and not a.is_ego]
    ag = [scene.agents[i] for i in sel]
    return {
        "ids": sel,
        "xy": tr[sel, :2],
        "lwh": np.array([(a.length, a.width, a.height) for a in ag], float).reshape(-1, 3),
        "yaw": tr[sel, 2],
        "color": [a.color for a in ag],
    }


def scene_signal(scene, sample: int):
    """``(arm, turn) -> green`` for the signal heads at ``sample`` (None without a junction)."""
    j = scene.net.junction
    if j is None:
        return None
    from prismad.data.world import BURN_IN  # noqa: F401  (time base: sample 0 is t = 0)

    t = sample * 0.5
    return lambda arm, turn: j.movement_green(arm, turn, t)


class SceneCamera:
    """Renders the frames of one recorded scene at one output size (the dataset's view).

    The intrinsics are the native rig's after :func:`prismad.preprocess.adjust_intrinsics`
    to ``(height, width)``, so images match what the server's preprocessing would give.
    """

    def __init__(self, scene, height: int, width: int, intrinsics=None, cam2ego=None, src_hw=None):
        from prismad.camera import default_rig, native_hw
        from prismad.preprocess import adjust_intrinsics, ego2img_matrix

        if intrinsics is None or cam2ego is None:
            intrinsics, cam2ego = default_rig()
            src_hw = native_hw()
        src_hw = src_hw or native_hw()
        self.k = np.stack([adjust_intrinsics(k, src_hw, (height, width)) for k in intrinsics])
        self.cam2ego = np.asarray(cam2ego, float)
        self.ego2img = ego2img_matrix(self.k, self.cam2ego).astype(np.float32)
        self.scene = scene
        static = getattr(scene, "_static_world", None)
        if static is None:
            rng = np.random.default_rng(np.random.SeedSequence([int(scene.seed), 3]))
            static = StaticWorld(scene.net, scene.appearance, rng)
            scene._static_world = static
        self.renderer = Renderer(static, self.k, self.cam2ego, height, width)

    def box_pixels(self, sample: int) -> dict[int, int]:
        """Visible pixels of every actor box at ``sample`` (:meth:`Renderer.box_pixels`), by
        the actor's index in ``scene.agents``."""
        boxes = scene_boxes(self.scene, sample)
        return dict(zip(boxes["ids"], self.renderer.box_pixels(self.scene.ego2world(sample), boxes).tolist()))

    def render(self, sample: int) -> np.ndarray:
        return self.renderer.render(self.scene.ego2world(sample), scene_boxes(self.scene, sample),
                                    scene_signal(self.scene, sample),
                                    frame_seed=int(self.scene.seed) * 1000 + sample)
