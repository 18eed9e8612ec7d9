"""Road geometry: dense paths, multi-lane roads, 4-way junctions, map elements.

Everything here is static and in a scene-local world frame (metres, right-hand traffic).
A :class:`Road` is a reference line (the centre line between the two directions) with
``n_out`` lanes on its right (travelling along the reference line) and ``n_in`` lanes on its
left (travelling against it); lanes are 3.5 m wide, lane 0 is the one nearest the centre line.
A :class:`Network` holds the roads, an optional signalised 4-way junction, pedestrian
crossings, and the map polylines by class (divider, ped_crossing, boundary) that the ground
truth and the renderer both read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

LANE_WIDTH = 3.5
PATH_STEP = 0.5  # metres between samples of a dense path


class Path:
    """A dense 2D polyline with arc length, heading and curvature, queried by arc length."""

    def __init__(self, xy: np.ndarray):
        xy = np.asarray(xy, np.float64)
        seg = np.diff(xy, axis=0)
        keep = np.concatenate([[True], np.linalg.norm(seg, axis=1) > 1e-6])
        xy = xy[keep]
        if len(xy) < 2:
            raise ValueError("a path needs two distinct points")
        self.xy = xy
        seg = np.diff(xy, axis=0)
        seglen = np.linalg.norm(seg, axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seglen)])
        self.length = float(self.s[-1])
        h = np.arctan2(seg[:, 1], seg[:, 0])
        self.heading = np.unwrap(np.concatenate([h, h[-1:]]))
        # curvature from the heading change per metre (smoothed over a few samples)
        dh = np.gradient(self.heading, self.s)
        k = np.ones(5) / 5.0
        self.curvature = np.convolve(np.pad(dh, 2, mode="edge"), k, mode="valid")

    def point(self, s):
        s = np.clip(s, 0.0, self.length)
        return np.stack([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])], -1)

    def pose(self, s):
        """``(x, y, yaw)`` arrays at arc lengths ``s`` (clamped to the path)."""
        s = np.clip(s, 0.0, self.length)
        return (np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1]),
                np.interp(s, self.s, self.heading))

    def curv(self, s):
        return np.interp(np.clip(s, 0.0, self.length), self.s, self.curvature)

    def offset(self, d: float) -> "Path":
        """The parallel path ``d`` metres to the left (negative: right)."""
        n = np.stack([-np.sin(self.heading), np.cos(self.heading)], -1)
        return Path(self.xy + d * n)

    def reversed(self) -> "Path":
        return Path(self.xy[::-1].copy())

    def project(self, p) -> tuple[float, float]:
        """``(s, lateral)`` of the nearest path sample to point ``p`` (lateral > 0: left)."""
        d = np.linalg.norm(self.xy - np.asarray(p)[None], axis=1)
        i = int(np.argmin(d))
        h = self.heading[i]
        v = np.asarray(p) - self.xy[i]
        return (float(self.s[i] + v[0] * math.cos(h) + v[1] * math.sin(h)),
                float(-v[0] * math.sin(h) + v[1] * math.cos(h)))


def concat_paths(paths: list[Path]) -> Path:
    return Path(np.concatenate([p.xy for p in paths], axis=0))


def turtle(start, heading: float, pieces: list[tuple[float, float]], step: float = PATH_STEP) -> Path:
    """A polyline from ``(length, curvature)`` pieces (curvature 0: straight, >0: left)."""
    pts = [np.asarray(start, np.float64)]
    x, y = pts[0]
    h = heading
    for length, kappa in pieces:
        n = max(1, int(math.ceil(length / step)))
        ds = length / n
        for _ in range(n):
            if abs(kappa) < 1e-9:
                x += ds * math.cos(h)
                y += ds * math.sin(h)
            else:  # exact arc step
                h2 = h + kappa * ds
                x += (math.sin(h2) - math.sin(h)) / kappa
                y += -(math.cos(h2) - math.cos(h)) / kappa
                h = h2
            pts.append(np.array([x, y]))
    return Path(np.stack(pts))


def hermite(p0, h0: float, p1, h1: float, step: float = PATH_STEP, tension: float = 1.0) -> Path:
    """A cubic Hermite curve from pose (p0, h0) to pose (p1, h1): junction connectors."""
    p0, p1 = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
    chord = float(np.linalg.norm(p1 - p0))
    m0 = tension * chord * np.array([math.cos(h0), math.sin(h0)])
    m1 = tension * chord * np.array([math.cos(h1), math.sin(h1)])
    n = max(4, int(math.ceil(chord * 1.6 / step)))
    t = np.linspace(0.0, 1.0, n)[:, None]
    h00, h10 = 2 * t**3 - 3 * t**2 + 1, t**3 - 2 * t**2 + t
    h01, h11 = -2 * t**3 + 3 * t**2, t**3 - t**2
    return Path(h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1)


def random_road_pieces(rng: np.random.Generator, length: float, straight_first: float,
                       curve_prob: float) -> list[tuple[float, float]]:
    """Straights and arcs (radius 30-250 m, up to ~70 degrees) totalling ``length`` metres."""
    pieces = [(straight_first, 0.0)]
    total = straight_first
    while total < length:
        if rng.random() < curve_prob:
            radius = float(rng.choice([30.0, 45.0, 60.0, 90.0, 140.0, 250.0]))
            angle = math.radians(rng.uniform(20.0, 70.0))
            seg = radius * angle
            pieces.append((seg, rng.choice([-1.0, 1.0]) / radius))
        else:
            seg = float(rng.uniform(30.0, 120.0))
            pieces.append((seg, 0.0))
        total += seg
    return pieces


@dataclass
class Road:
    ref: Path  # reference line (centre between directions)
    n_out: int  # lanes on the right, travelling along ref
    n_in: int  # lanes on the left, travelling against ref
    shoulder_right: float = 0.0  # parking strip width beyond the outermost lane
    shoulder_left: float = 0.0
    start_trim: float = 0.0  # first metres of ref where dividers are not drawn (junction mouth)

    @property
    def half_right(self) -> float:
        return self.n_out * LANE_WIDTH + self.shoulder_right

    @property
    def half_left(self) -> float:
        return self.n_in * LANE_WIDTH + self.shoulder_left

    def lane(self, direction: str, i: int) -> Path:
        """Centre line of lane ``i`` (0 = nearest the centre) of direction 'out' or 'in'."""
        if direction == "out":
            return self.ref.offset(-(i + 0.5) * LANE_WIDTH)
        return self.ref.offset((i + 0.5) * LANE_WIDTH).reversed()


@dataclass
class Crossing:
    """A zebra crossing across a road: ``s0..s1`` along the road's reference line."""

    road: int
    s0: float
    s1: float
    polygon: np.ndarray  # (4, 2) world corners
    arm: int = -1  # junction arm it belongs to, -1 for mid-block


MAIN_THROUGH, MAIN_LEFT, CROSS_THROUGH, CROSS_LEFT = range(4)


@dataclass
class Junction:
    """A signalised 4-way junction at ``center``; arm k leaves along ``heading + k*90 deg``.

    Signal plan (conflict-free, so vehicles never meet inside the junction): main road
    (arms 0 and 2) straight + right, main road protected left, cross road (arms 1 and 3)
    straight + right, cross road protected left, each followed by ``clearance`` seconds of
    all-red; the cycle ends with an all-pedestrian ``walk`` phase (every vehicle light red).
    Opposite left turns pass each other, and right turns never cross the oncoming flow.
    """

    center: np.ndarray
    heading: float
    arms: list[int]  # road index per arm; each arm's ref starts at the junction mouth
    polygon: np.ndarray  # road surface inside the junction (closed polygon)
    green: tuple[float, float, float, float] = (10.0, 4.0, 7.0, 4.0)  # per phase above
    clearance: float = 2.0
    walk: float = 6.0
    offset: float = 0.0  # cycle offset (seconds)

    @property
    def cycle(self) -> float:
        return float(sum(self.green) + 4 * self.clearance + self.walk)

    @staticmethod
    def phase_of(arm: int, turn: str) -> int:
        left = turn == "left"
        return (CROSS_LEFT if left else CROSS_THROUGH) if arm % 2 else (MAIN_LEFT if left else MAIN_THROUGH)

    def slot(self, phase: int) -> tuple[float, float]:
        """Start and end of ``phase``'s green within the cycle."""
        t0 = sum(self.green[k] + self.clearance for k in range(phase))
        return float(t0), float(t0 + self.green[phase])

    def phase_time(self, t: float) -> float:
        return (t + self.offset) % self.cycle

    def movement_green(self, arm: int, turn: str, t: float) -> bool:
        a, b = self.slot(self.phase_of(arm, turn))
        return a <= self.phase_time(t) < b

    def arm_green(self, arm: int, t: float) -> bool:
        """Whether any movement of ``arm`` has green (for the signal heads)."""
        return self.movement_green(arm, "straight", t) or self.movement_green(arm, "left", t)

    def walk_phase(self, t: float) -> bool:
        return self.phase_time(t) >= self.cycle - self.walk


@dataclass
class Network:
    roads: list[Road]
    junction: Junction | None
    crossings: list[Crossing] = field(default_factory=list)
    # map polylines in world coordinates by class name -> list of (K, 2) arrays
    map_lines: dict = field(default_factory=dict)
    # render decorations: list of (kind, polygon) on the ground
    stop_lines: list = field(default_factory=list)

    def transform(self, m: np.ndarray) -> None:
        """Apply a rigid 2D transform (3x3 homogeneous) to everything, in place."""
        r, t = m[:2, :2], m[:2, 2]
        rot = math.atan2(m[1, 0], m[0, 0])

        def tp(xy):
            return np.asarray(xy) @ r.T + t

        for road in self.roads:
            road.ref = Path(tp(road.ref.xy))
        if self.junction is not None:
            j = self.junction
            j.center = tp(j.center)
            j.heading += rot
            j.polygon = tp(j.polygon)
        for c in self.crossings:
            c.polygon = tp(c.polygon)
        self.map_lines = {k: [tp(x) for x in v] for k, v in self.map_lines.items()}
        self.stop_lines = [tp(p) for p in self.stop_lines]


def road_edges(road: Road, s0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Right and left kerb polylines from arc length ``s0`` on."""
    keep = road.ref.s >= s0
    ref = Path(road.ref.xy[keep]) if keep.sum() >= 2 else road.ref
    return ref.offset(-road.half_right).xy, ref.offset(road.half_left).xy


def _trim(path: Path, s0: float) -> np.ndarray:
    keep = path.s >= s0
    return path.xy[keep] if keep.sum() >= 2 else path.xy


def road_map_lines(road: Road, crossings: list[Crossing], idx: int) -> dict:
    """Dividers (centre + lane dividers) and boundaries of one road."""
    lines = {"divider": [], "boundary": [], "ped_crossing": []}
    s0 = road.start_trim
    offsets = [0.0] if (road.n_in > 0 and road.n_out > 0) else []
    offsets += [-i * LANE_WIDTH for i in range(1, road.n_out)]
    offsets += [i * LANE_WIDTH for i in range(1, road.n_in)]
    for off in offsets:
        lines["divider"].append(_trim(road.ref.offset(off), s0))
    right, left = road_edges(road)
    lines["boundary"] += [right, left]
    for c in crossings:
        if c.road == idx:
            lines["ped_crossing"].append(np.concatenate([c.polygon, c.polygon[:1]]))
    return lines


def quad_bezier(p0, q, p1, n: int = 12) -> np.ndarray:
    t = np.linspace(0, 1, n)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * q + t**2 * p1


def build_junction_network(rng: np.random.Generator, n_main: int, n_cross: int,
                           arm_lengths: list[float], curve_prob: float,
                           shoulders: list[float]) -> Network:
    """A signalised 4-way junction at the origin; arm 2 comes from the west (-x).

    Arms 0 and 2 are the main road (``n_main`` lanes per direction), arms 1 and 3 the cross
    road. Each arm's reference line starts at the junction mouth and heads outwards: a
    straight approach (stop line and zebra crossing), then random straights and curves.
    """
    hw = [n_main * LANE_WIDTH, n_cross * LANE_WIDTH]
    corner_r = 4.0
    roads, crossings, stop_lines = [], [], []
    for k in range(4):
        d = k * math.pi / 2
        axis = k % 2
        mouth = hw[1 - axis] + corner_r  # distance from the centre to the arm's mouth
        start = np.array([math.cos(d), math.sin(d)]) * mouth
        pieces = random_road_pieces(rng, arm_lengths[k], straight_first=35.0, curve_prob=curve_prob)
        n = n_main if axis == 0 else n_cross
        road = Road(turtle(start, d, pieces), n_out=n, n_in=n,
                    shoulder_right=shoulders[k], shoulder_left=0.0, start_trim=0.0)
        roads.append(road)
        # zebra crossing right at the mouth, stop line just outside it
        cw = 3.5
        s0, s1 = 1.0, 1.0 + cw
        crossings.append(_crossing_polygon(road, len(roads) - 1, s0, s1, arm=k))
        road.start_trim = s1 + 1.0
        # the stop line spans the inbound lanes (left of ref)
        sl = s1 + 1.0
        x, y, h = road.ref.pose(np.array([sl, sl + 0.4]))
        nx, ny = -math.sin(h[0]), math.cos(h[0])
        w = road.n_in * LANE_WIDTH
        stop_lines.append(np.array([[x[0], y[0]], [x[1], y[1]],
                                    [x[1] + w * nx, y[1] + w * ny], [x[0] + w * nx, y[0] + w * ny]]))
    # junction surface: the four mouths joined by quadratic corner curves
    poly = []
    boundary = []
    for k in range(4):
        a, b = roads[k], roads[(k + 1) % 4]
        pa = a.ref.xy[0] + a.half_left * np.array([-math.sin(a.ref.heading[0]), math.cos(a.ref.heading[0])])
        pb = b.ref.xy[0] - b.half_right * np.array([-math.sin(b.ref.heading[0]), math.cos(b.ref.heading[0])])
        da = np.array([math.cos(a.ref.heading[0]), math.sin(a.ref.heading[0])])
        db = np.array([math.cos(b.ref.heading[0]), math.sin(b.ref.heading[0])])
        # control point: where the two kerb lines meet
        q = _line_intersection(pa, da, pb, db)
        curve = quad_bezier(pa, q, pb)
        boundary.append(curve)
        pra = a.ref.xy[0] - a.half_right * np.array([-math.sin(a.ref.heading[0]), math.cos(a.ref.heading[0])])
        poly.append(pra[None])
        poly.append(curve)
    junction = Junction(center=np.zeros(2), heading=0.0, arms=[0, 1, 2, 3],
                        polygon=np.concatenate(poly))
    net = Network(roads=roads, junction=junction, crossings=crossings, stop_lines=stop_lines)
    net.map_lines = _collect_lines(net)
    net.map_lines["boundary"] += boundary
    return net


def _line_intersection(p, d, q, e) -> np.ndarray:
    a = np.array([[d[0], -e[0]], [d[1], -e[1]]])
    if abs(np.linalg.det(a)) < 1e-9:
        return (p + q) / 2
    t = np.linalg.solve(a, q - p)
    return p + t[0] * d


def _crossing_polygon(road: Road, idx: int, s0: float, s1: float, arm: int = -1) -> Crossing:
    x, y, h = road.ref.pose(np.array([s0, s1]))
    n = np.stack([-np.sin(h), np.cos(h)], -1)
    p = np.stack([x, y], -1)
    left = p + road.half_left * n
    right = p - road.half_right * n
    poly = np.array([right[0], right[1], left[1], left[0]])
    return Crossing(road=idx, s0=s0, s1=s1, polygon=poly, arm=arm)


def _collect_lines(net: Network) -> dict:
    lines = {"divider": [], "ped_crossing": [], "boundary": []}
    for i, road in enumerate(net.roads):
        for k, v in road_map_lines(road, net.crossings, i).items():
            lines[k] += v
    return lines


def build_corridor_network(rng: np.random.Generator, n_out: int, n_in: int, length: float,
                           curve_prob: float, shoulder: float, midblock: int) -> Network:
    """One long road (no junction) with straights, curves and mid-block crossings."""
    pieces = random_road_pieces(rng, length, straight_first=40.0, curve_prob=curve_prob)
    road = Road(turtle(np.zeros(2), 0.0, pieces), n_out=n_out, n_in=n_in,
                shoulder_right=shoulder, shoulder_left=shoulder if n_in else 0.0)
    net = Network(roads=[road], junction=None)
    for _ in range(midblock):
        s0 = float(rng.uniform(80.0, road.ref.length - 60.0))
        net.crossings.append(_crossing_polygon(road, 0, s0, s0 + 3.5))
    net.map_lines = _collect_lines(net)
    return net


def junction_connector(net: Network, arm_in: int, lane_in: int, arm_out: int, lane_out: int) -> Path:
    """The path inside the junction from an inbound lane's end to an outbound lane's start."""
    a, b = net.roads[arm_in], net.roads[arm_out]
    pin = a.lane("in", lane_in)
    pout = b.lane("out", lane_out)
    return hermite(pin.xy[-1], float(pin.heading[-1]), pout.xy[0], float(pout.heading[0]), tension=0.9)


def route_path(net: Network, arm_in: int, lane_in: int, arm_out: int, lane_out: int) -> tuple[Path, float, float]:
    """Inbound lane + connector + outbound lane, with the arc lengths of the stop line and of
    the junction exit on the combined path."""
    a = net.roads[arm_in]
    pin = a.lane("in", lane_in)
    con = junction_connector(net, arm_in, lane_in, arm_out, lane_out)
    pout = net.roads[arm_out].lane("out", lane_out)
    path = concat_paths([pin, con, pout])
    stop_s = pin.length - a.start_trim
    exit_s = pin.length + con.length
    return path, stop_s, exit_s
