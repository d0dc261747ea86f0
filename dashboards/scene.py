"""Scene geometry for one recorded episode, shared by the replay viewer and the static HTML export.

All geometry is built once (``EpisodeScene.__init__``); ``set_step`` then only moves nodes (positions,
the current formation polygon, the collision highlight), sending a message only for what changed.
The world is z-up; the field lies in the xy-plane.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import viser

from dashboards.recording import Recording
from formation.env.geometry import formation_order  # the trajectory PNG draws the same polygon

RGB = tuple[int, int, int]

AGENT_COLORS: tuple[RGB, ...] = (
    (31, 119, 180),  # blue
    (214, 39, 40),  # red
    (44, 160, 44),  # green
    (148, 103, 189),  # purple
    (23, 190, 207),  # cyan
    (227, 119, 194),  # pink
    (188, 189, 34),  # olive
    (140, 86, 75),  # brown
)
DYNAMIC_COLOR: RGB = (255, 127, 14)  # orange
STATIC_COLOR: RGB = (96, 96, 96)  # dark grey
TRACK_COLOR: RGB = (255, 187, 120)  # light orange
KEYFRAME_COLOR: RGB = (120, 120, 120)
FORMATION_COLOR: RGB = (20, 20, 20)
COLLISION_COLOR: RGB = (255, 0, 0)
BOUND_COLOR: RGB = (230, 120, 120)


def _swatch(rgb: RGB) -> str:
    return f'<span style="color: rgb{rgb}; font-size: 1.2em">&#9632;</span>'


# what each colour is (the viewer's Legend folder): nothing on the canvas says it
LEGEND_HTML = "<div style='font-size: 0.85em; line-height: 1.5'>" + "<br>".join([
    f"{''.join(_swatch(c) for c in AGENT_COLORS[:3])} agents a0, a1, a2, ... (discs), their goal slots (rings), "
    "paths; overlaid (Compare: overlay), these colours are the methods instead, each one's chip in the Status table",
    f"{_swatch(FORMATION_COLOR)} the formation now &nbsp; {_swatch(KEYFRAME_COLOR)} the formation at the keyframes",
    f"{_swatch(DYNAMIC_COLOR)} moving obstacles &nbsp; {_swatch(TRACK_COLOR)} their tracks",
    f"{_swatch(STATIC_COLOR)} static obstacles",
    f"{_swatch(BOUND_COLOR)} the field's edge: a centre past it is out of bounds",
    f"{_swatch(COLLISION_COLOR)} a collision: rings on both bodies and a link",
    "Formation error: the Laplacian error f of SPEC 2, scale-free (0: the desired shape at any size; "
    "the slots' distance error is in results.json)",
]) + "</div>"

LAYERS: tuple[str, ...] = (
    "grid",
    "labels",
    "goals",
    "paths",
    "tracks",
    "keyframes",
    "formation",
    "collision",
)

Z_GRID, Z_GOAL, Z_TRACK, Z_PATH, Z_KEY, Z_FORM = 0.0, 0.004, 0.008, 0.012, 0.016, 0.02
AGENT_H, OBST_H = 0.14, 0.1


def agent_color(i: int) -> RGB:
    return AGENT_COLORS[i % len(AGENT_COLORS)]


def polygon_segments(points: np.ndarray, order: np.ndarray, z: float) -> np.ndarray:
    """Closed polygon through ``points[order]`` as line segments ``[K, 2, 3]`` (a single segment for 2)."""
    p = np.asarray(points, dtype=np.float32)[order]
    n = p.shape[0]
    if n < 2:
        return np.zeros((0, 2, 3), np.float32)
    nxt = np.roll(p, -1, axis=0)
    k = n if n > 2 else 1
    seg = np.zeros((k, 2, 3), np.float32)
    seg[:, 0, :2] = p[:k]
    seg[:, 1, :2] = nxt[:k]
    seg[:, :, 2] = z
    return seg


def circle_segments(radius: float, z: float, n: int = 40) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, n + 1, dtype=np.float64)
    pts = np.stack([radius * np.cos(a), radius * np.sin(a), np.full_like(a, z)], axis=-1)
    return np.stack([pts[:-1], pts[1:]], axis=1).astype(np.float32)


def disc_mesh(segments: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder of radius 1 and height 1 centred at the origin, axis z: (vertices, faces)."""
    a = np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], axis=-1)
    top = np.concatenate([ring, np.full((segments, 1), 0.5)], axis=1)
    bottom = np.concatenate([ring, np.full((segments, 1), -0.5)], axis=1)
    verts = np.concatenate([top, bottom, [[0, 0, 0.5], [0, 0, -0.5]]]).astype(np.float32)
    i = np.arange(segments)
    j = (i + 1) % segments
    ct, cb = 2 * segments, 2 * segments + 1
    faces = np.concatenate(
        [
            np.stack([np.full(segments, ct), i, j], axis=1),  # top, counter-clockwise seen from +z
            np.stack([np.full(segments, cb), j + segments, i + segments], axis=1),
            np.stack([i, i + segments, j], axis=1),  # sides
            np.stack([j, i + segments, j + segments], axis=1),
        ]
    ).astype(np.uint32)
    return verts, faces


def polyline_segments(xy: np.ndarray, z: float) -> np.ndarray:
    """Segments between consecutive finite points of ``xy [T, 2]``."""
    a, b = xy[:-1], xy[1:]
    ok = np.isfinite(a).all(axis=-1) & np.isfinite(b).all(axis=-1)
    seg = np.zeros((int(ok.sum()), 2, 3), np.float32)
    seg[:, 0, :2] = a[ok]
    seg[:, 1, :2] = b[ok]
    seg[:, :, 2] = z
    return seg


def keyframe_steps(num_steps: int, count: int) -> list[int]:
    """``count`` instants spread evenly over [0, T] (always including the first and the last)."""
    if count <= 0:
        return []
    if count == 1 or num_steps == 0:
        return [0]
    return sorted({int(round(x)) for x in np.linspace(0, num_steps, count)})


def describe_collision(rec: Recording) -> str:
    col = rec.collision
    if col is None:
        return "none"
    kind = {"agent": "agent", "dynamic": "dynamic obstacle", "static": "static obstacle"}[col["other_kind"]]
    return f"agent a{col['agent']} hit {kind} {col['other']} at t={rec.time_at(col['step']):.2f} s"


class EpisodeScene:
    """All scene nodes of one recording under ``prefix``, placed at ``origin`` (world xy offset).

    ``color`` draws every agent (and its path) in one colour, used to tell methods apart when
    overlaying; by default each agent has its own colour. ``draw_field`` / ``draw_obstacles`` let
    overlaid recordings share the field and the obstacles of the first one.
    """

    def __init__(
        self,
        scene: viser.SceneApi,
        rec: Recording,
        prefix: str,
        *,
        origin: Sequence[float] = (0.0, 0.0),
        color: RGB | None = None,
        opacity: float | None = None,
        title: str | None = None,
        label_prefix: str = "",
        draw_field: bool = True,
        draw_obstacles: bool = True,
        keyframes: int = 5,
        visible_layers: dict[str, bool] | None = None,
    ) -> None:
        self.scene = scene
        self.rec = rec
        self.prefix = prefix.rstrip("/")
        self.origin = np.array([float(origin[0]), float(origin[1])], np.float32)
        self.color = color
        self.opacity = opacity
        self.label_prefix = label_prefix
        self.step = -1
        self.layers: dict[str, list[viser.SceneNodeHandle]] = {name: [] for name in LAYERS}
        self.layer_visible = {name: True for name in LAYERS}
        if visible_layers:
            self.layer_visible.update({k: bool(v) for k, v in visible_layers.items() if k in LAYERS})
        self._order = formation_order(rec.offsets)
        self._keyframe_count = keyframes
        n, m = rec.num_agents, rec.num_obstacles
        # Positions offset into the world frame, precomputed once (float32, [T+1, N, 3]).
        self._agent_xyz = self._lift(rec.agent_pos, AGENT_H / 2)
        self._obst_xyz = self._lift(rec.obstacle_pos, OBST_H / 2) if m else np.zeros((rec.num_steps + 1, 0, 3))
        self._agent_sent = np.full((n, 3), np.nan, np.float32)
        self._obst_sent = np.full((m, 3), np.nan, np.float32)
        self._obst_shown = np.ones(m, bool)
        self._collision_shown: bool | None = None
        self._collision_sent = np.full((2, 3), np.nan, np.float32)
        # An explicit parent frame, so that removing it removes the whole episode.
        self.root = scene.add_frame(self.prefix, show_axes=False)

        if draw_field:
            self._build_field(title)
        self._build_goals()
        self._build_paths()
        self.obstacles: list[viser.SceneNodeHandle] = []
        if draw_obstacles and m:
            self._build_tracks()
            self._build_obstacles()
        self.keyframes: list[viser.SceneNodeHandle] = []
        self._build_keyframes(keyframes)
        self.formation: viser.LineSegmentsHandle | None = None
        if n >= 2:
            seg = polygon_segments(rec.agent_pos[0], self._order, Z_FORM)
            self.formation = self.scene.add_line_segments(
                f"{self.prefix}/formation",
                seg + self._origin3(),
                FORMATION_COLOR if color is None else color,
                thickness=0.05,
            )
            self.layers["formation"].append(self.formation)
        self.agents: list[viser.SceneNodeHandle] = []
        self.labels: list[viser.LabelHandle] = []
        self._build_agents()
        self.collision_nodes: list[viser.SceneNodeHandle] = []
        self._build_collision()
        for name, handles in self.layers.items():
            if not self.layer_visible[name]:
                for h in handles:
                    h.visible = False
        self.set_step(0)

    # -- building ---------------------------------------------------------------------------------------

    def _origin3(self) -> np.ndarray:
        return np.array([self.origin[0], self.origin[1], 0.0], np.float32)

    def _lift(self, xy: np.ndarray, z: float) -> np.ndarray:
        out = np.empty((*xy.shape[:-1], 3), np.float32)
        out[..., :2] = xy + self.origin
        out[..., 2] = z
        return out

    def _agent_rgb(self, i: int) -> RGB:
        return self.color if self.color is not None else agent_color(i)

    def _build_field(self, title: str | None) -> None:
        fh = self.rec.field_half
        ox, oy = float(self.origin[0]), float(self.origin[1])
        grid = self.scene.add_grid(
            f"{self.prefix}/field/grid",
            width=2 * fh,
            height=2 * fh,
            plane="xy",
            cell_size=1.0,
            cell_color=(215, 215, 215),
            section_size=5.0,
            section_color=(150, 150, 150),
            position=(ox, oy, Z_GRID),
        )
        b = float(self.rec.meta["bound"])
        corners = np.array([[-b, -b], [b, -b], [b, b], [-b, b]], np.float32)
        bound = self.scene.add_line_segments(
            f"{self.prefix}/field/bound",
            polygon_segments(corners, np.arange(4), Z_GRID + 0.002) + self._origin3(),
            BOUND_COLOR,
            thickness=0.03,
        )
        self.layers["grid"] += [grid, bound]
        if title:
            lbl = self.scene.add_label(
                f"{self.prefix}/field/title",
                title,
                position=(ox - fh, oy + fh + 0.3, 0.0),
                anchor="bottom-left",
                font_screen_scale=1.3,
            )
            self.layers["grid"].append(lbl)

    def _build_goals(self) -> None:
        r = self.rec.agent_radius
        for i, g in enumerate(self.rec.goals):
            h = self.scene.add_cylinder(
                f"{self.prefix}/goals/g{i}",
                radius=r,
                height=0.01,
                color=self._agent_rgb(i),
                opacity=0.3,
                cast_shadow=False,
                receive_shadow=False,
                position=(float(g[0] + self.origin[0]), float(g[1] + self.origin[1]), Z_GOAL),
            )
            ring = self.scene.add_line_segments(
                f"{self.prefix}/goals/g{i}/ring",
                circle_segments(r, 0.006),
                self._agent_rgb(i),
                thickness=0.03,
            )
            self.layers["goals"] += [h, ring]

    def _build_paths(self) -> None:
        segs, cols = [], []
        for i in range(self.rec.num_agents):
            s = polyline_segments(self.rec.agent_pos[:, i], Z_PATH)
            segs.append(s)
            cols.append(np.broadcast_to(np.array(self._agent_rgb(i), np.uint8), (s.shape[0], 2, 3)))
        seg = np.concatenate(segs) if segs else np.zeros((0, 2, 3), np.float32)
        if seg.shape[0] == 0:
            return
        h = self.scene.add_line_segments(
            f"{self.prefix}/paths",
            seg + self._origin3(),
            np.concatenate(cols),
            thickness=0.04,
        )
        self.layers["paths"].append(h)

    def _build_tracks(self) -> None:
        segs = [
            polyline_segments(self.rec.obstacle_pos[:, j], Z_TRACK)
            for j in range(self.rec.num_obstacles)
            if not self.rec.obstacle_static[j]
        ]
        seg = np.concatenate(segs) if segs else np.zeros((0, 2, 3), np.float32)
        if seg.shape[0] == 0:
            return
        h = self.scene.add_line_segments(f"{self.prefix}/tracks", seg + self._origin3(), TRACK_COLOR, thickness=0.03)
        self.layers["tracks"].append(h)

    def _build_obstacles(self) -> None:
        r = self.rec.obstacle_radius
        for j in range(self.rec.num_obstacles):
            static = bool(self.rec.obstacle_static[j])
            p = self._obst_xyz[0, j]
            h = self.scene.add_cylinder(
                f"{self.prefix}/obstacles/{'s' if static else 'd'}{j}",
                radius=r,
                height=OBST_H,
                color=STATIC_COLOR if static else DYNAMIC_COLOR,
                opacity=self.opacity,
                cast_shadow=False,
                position=tuple(float(v) for v in np.nan_to_num(p)),
            )
            self.obstacles.append(h)

    def _build_keyframes(self, count: int) -> None:
        for h in self.keyframes:
            h.remove()
        self.layers["keyframes"] = []
        self.keyframes = []
        if self.rec.num_agents < 2:
            return
        col = KEYFRAME_COLOR if self.color is None else self.color
        for k, t in enumerate(keyframe_steps(self.rec.num_steps, count)):
            pts = self.rec.agent_pos[t]
            seg = polygon_segments(pts, self._order, Z_KEY) + self._origin3()
            line = self.scene.add_line_segments(f"{self.prefix}/keyframes/k{k}", seg, col, thickness=0.035)
            top = pts[:, 1].max() + self.rec.agent_radius + 0.15
            label = self.scene.add_label(
                f"{self.prefix}/keyframes/k{k}_label",  # a sibling: a child went with its line's removal (a warning)
                f"t={self.rec.time_at(t):.1f}s",
                position=(float(pts[:, 0].mean() + self.origin[0]), float(top + self.origin[1]), Z_KEY),
                anchor="bottom-center",
                font_screen_scale=0.8,
            )
            self.keyframes += [line, label]
        self.layers["keyframes"] = list(self.keyframes)
        if not self.layer_visible["keyframes"]:
            for h in self.keyframes:
                h.visible = False

    def set_keyframes(self, count: int) -> None:
        if count != self._keyframe_count:
            self._keyframe_count = count
            self._build_keyframes(count)

    def _build_agents(self) -> None:
        r = self.rec.agent_radius
        for i in range(self.rec.num_agents):
            p = self._agent_xyz[0, i]
            h = self.scene.add_cylinder(
                f"{self.prefix}/agents/a{i}",
                radius=r,
                height=AGENT_H,
                color=self._agent_rgb(i),
                opacity=self.opacity,
                cast_shadow=False,
                position=tuple(float(v) for v in p),
            )
            lbl = self.scene.add_label(
                f"{self.prefix}/agents/a{i}/label",
                f"{self.label_prefix}a{i}",
                position=(r * 0.75, r * 0.75, 0.1),
                anchor="bottom-left",
                font_screen_scale=0.8,
            )
            self.agents.append(h)
            self.labels.append(lbl)
        self.layers["labels"] += list(self.labels)

    def _build_collision(self) -> None:
        col = self.rec.collision
        if col is None:
            return
        ra = self.rec.agent_radius
        rb = ra if col["other_kind"] == "agent" else self.rec.obstacle_radius
        ring_a = self.scene.add_line_segments(
            f"{self.prefix}/collision/a", circle_segments(ra + 0.12, 0.1), COLLISION_COLOR, thickness=0.07
        )
        ring_b = self.scene.add_line_segments(
            f"{self.prefix}/collision/b", circle_segments(rb + 0.12, 0.1), COLLISION_COLOR, thickness=0.07
        )
        link = self.scene.add_line_segments(
            f"{self.prefix}/collision/link",
            np.zeros((1, 2, 3), np.float32),
            COLLISION_COLOR,
            thickness=0.05,
        )
        self.collision_nodes = [ring_a, ring_b, link]
        for h in self.collision_nodes:
            h.visible = False
        self._collision_shown = False

    # -- updates ----------------------------------------------------------------------------------------

    def collision_pair_xyz(self, step: int) -> np.ndarray | None:
        """World positions of the colliding pair at ``step`` (clamped), or None without a collision."""
        col = self.rec.collision
        if col is None:
            return None
        t = min(max(step, 0), self.rec.num_steps)
        a = self._agent_xyz[t, col["agent"]]
        if col["other_kind"] == "agent":
            b = self._agent_xyz[t, col["other"]]
        else:
            b = np.array([*(self.rec.obstacle_pos[t, col["other"]] + self.origin), OBST_H / 2], np.float32)
        return np.stack([a, b])

    def collision_active(self, step: int) -> bool:
        col = self.rec.collision
        return col is not None and step >= col["step"]

    def set_step(self, step: int) -> int:
        """Move everything to recorded state ``step`` (clamped to [0, T]); returns the step shown."""
        t = min(max(int(step), 0), self.rec.num_steps)
        if t == self.step:
            return t
        self.step = t
        pos = self._agent_xyz[t]
        moved = ~np.all(np.abs(pos - self._agent_sent) < 1e-5, axis=1)
        for i in np.flatnonzero(moved):
            self.agents[i].position = pos[i]
        self._agent_sent[moved] = pos[moved]
        if self.obstacles:
            opos = self._obst_xyz[t]
            present = np.isfinite(opos).all(axis=1)
            for j in np.flatnonzero(present != self._obst_shown):
                self.obstacles[j].visible = bool(present[j])
            self._obst_shown = present
            with np.errstate(invalid="ignore"):
                omoved = present & ~np.all(np.abs(opos - self._obst_sent) < 1e-5, axis=1)
            for j in np.flatnonzero(omoved):
                self.obstacles[j].position = opos[j]
            self._obst_sent[omoved] = opos[omoved]
        if self.formation is not None:
            self.formation.points = polygon_segments(self.rec.agent_pos[t], self._order, Z_FORM) + self._origin3()
        if self.collision_nodes:
            self._update_collision(t)
        return t

    def _update_collision(self, t: int) -> None:
        active = self.collision_active(t)
        pair = self.collision_pair_xyz(t)
        assert pair is not None
        if active and not np.allclose(pair, self._collision_sent):
            ring_a, ring_b, link = self.collision_nodes
            ring_a.position = pair[0]
            ring_b.position = pair[1]
            link.points = np.array([[pair[0] + [0, 0, 0.1], pair[1] + [0, 0, 0.1]]], np.float32)
            self._collision_sent = pair.copy()
        show = active and self.layer_visible["collision"]
        if show != self._collision_shown:
            for h in self.collision_nodes:
                h.visible = show
            self._collision_shown = show

    def set_layer_visible(self, name: str, visible: bool) -> None:
        if name not in self.layer_visible:
            raise KeyError(name)
        self.layer_visible[name] = visible
        if name == "collision":
            self._collision_shown = None
            if self.collision_nodes:
                self._update_collision(max(self.step, 0))
            return
        for h in self.layers[name]:
            h.visible = visible

    def remove(self) -> None:
        """Remove every node of this episode from the scene."""
        self.root.remove()


def field_camera(
    centers: Sequence[Sequence[float]],
    field_half: float,
    fov: float = math.radians(60.0),
    aspect: float = 1.4,
    panel: float = 0.0,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """A nearly top-down camera (position, look_at) that frames fields centred at ``centers``; ``panel``: the
    share of the canvas's width that a control panel covers on the right, kept free of the fields."""
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    lo = c.min(axis=0) - field_half
    hi = c.max(axis=0) + field_half
    hi[0] += (hi[0] - lo[0]) * panel / (1.0 - panel)
    hi[1] += 0.1 * field_half  # room for a field's title above it
    mid = (lo + hi) / 2
    half_w, half_h = (hi - lo) / 2 * 1.08
    tan = math.tan(fov / 2)
    h = max(half_h / tan, half_w / (tan * aspect))
    return (float(mid[0]), float(mid[1] - 0.02 * h), float(h)), (float(mid[0]), float(mid[1]), 0.0)
