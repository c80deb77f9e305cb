"""The viser side of the view: the 3D scene and the side panel of every browser connected.

Clouds are sent once per change of the server's cloud (decimated and coloured by
``clouds.shown_cloud``); a posed cloud then moves by its frame (position and
quaternion from the pose the server answered), so an update at 20 Hz carries a
few hundred bytes of poses, lines and text, not points. Points are float32 (viser's
default float16 would move a point 100 m away by centimetres) and flat-shaded,
so the browser shows exactly the colours sent.

Every call comes from the view's one update thread; viser's handles push their
messages to its event loop thread-safely, and ``atomic()`` makes one update
arrive as one.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import viser

from clearance.client.view import panel
from clearance.client.view.clouds import ShownCloud
from clearance.client.view.colors import GOAL_RGB, STATE_RGB, TRAIL_RGB, pair_state
from clearance.proto.errors import ClearanceError

#: Drawn size of a point, metres (the paper's scans are 3 cm apart).
POINT_SIZE_M = 0.03
LINE_THICKNESS_M = 0.02
TRAIL_THICKNESS_M = 0.02
#: Where the camera starts, from the centre of the site, in units of the site's diagonal.
CAMERA_DIRECTION = (0.12, -0.42, 0.62)
#: How far right of the site's centre the camera looks (so the site sits left of the panel), in diagonals.
PANEL_SHIFT = 0.22
#: Trail points drawn at most (the feed keeps more; every k-th is drawn).
TRAIL_DRAWN = 600


class PortTaken(ClearanceError):
    """The asked port was busy (viser would silently have taken the next free one)."""

    code = "port_taken"


def matrix_to_wxyz(R: np.ndarray) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z) of a rotation matrix R (3, 3), w >= 0 (Shepperd's method:
    the largest of the four squares is taken as the pivot, so it is stable for every rotation)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R, dtype=np.float64).tolist()
    tr = r00 + r11 + r22
    if tr > max(r00, r11, r22):
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 0.0))
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r11 - r00 - r22, 0.0))
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 + r22 - r00 - r11, 0.0))
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    n = math.sqrt(sum(x * x for x in q))
    sign = -1.0 if q[0] < 0.0 else 1.0
    return tuple(sign * x / n for x in q)  # type: ignore[return-value]


class View:
    """A viser server showing one scene.

    host, port : where the page is served (port 0: any free one; ``self.port`` tells).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, *, title: str = "clearance") -> None:
        self.server = viser.ViserServer(host=host, port=port, label=title, verbose=False)
        self.port = self.server.get_port()
        if port != 0 and self.port != port:  # viser tried port+1, ...: say so instead
            self.server.stop()
            raise PortTaken(f"port {port} on {host} is taken (--port: another one, or 0 for any free one)")
        self.host = host
        self.server.scene.set_up_direction("+z")
        self.server.gui.configure_theme(control_width="large", show_share_button=False)
        gui = self.server.gui
        self.md_server = gui.add_markdown("**server**: connecting")
        self.md_pairs = gui.add_markdown("pairs: (no scene yet)")
        self.md_controller = gui.add_markdown("controller: none heard")
        self.md_clouds = gui.add_markdown("clouds: none")
        self.md_legend = gui.add_markdown(panel.legend_md())
        self.md_footer = gui.add_markdown(panel.footer_md(0.0, 0))
        self._text: dict[int, str] = {}
        self.clouds: dict[str, Any] = {}  # name -> PointCloudHandle
        self.shown: dict[str, ShownCloud] = {}
        self._poses: dict[str, np.ndarray] = {}  # name -> the pose last sent
        self._lines: Any = None
        self._trail: Any = None
        self._goal: Any = None
        self._goal_at: tuple[float, float, float] | None = None  # where the goal was last drawn
        self._camera_set = False

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def stop(self) -> None:
        self.server.stop()

    # ------------------------------------------------------------ clouds
    def set_clouds(self, shown: dict[str, ShownCloud]) -> None:
        """Show exactly these clouds: new and changed ones are sent, gone ones removed."""
        with self.server.atomic():
            for name in list(self.clouds):
                if name not in shown:
                    self.clouds.pop(name).remove()
                    self.shown.pop(name, None)
                    self._poses.pop(name, None)
            for name, c in shown.items():
                if self.shown.get(name) is c:
                    continue
                old = self.clouds.pop(name, None)
                if old is not None:
                    old.remove()
                self._poses.pop(name, None)
                self.clouds[name] = self.server.scene.add_point_cloud(
                    f"/clouds/{name}", c.points_local, c.colors, point_size=POINT_SIZE_M, point_shading="flat",
                    precision="float32", visible=c.static)  # a posed cloud appears with its first pose
                self.shown[name] = c
        if not self._camera_set and shown:
            self._aim_camera(shown)

    def _aim_camera(self, shown: dict[str, ShownCloud]) -> None:
        """Look down at the box of the static clouds (the site) and the world origin (where a robot
        usually stands), from above its +x, -y corner, so a robot at the origin does not hide the site."""
        pts = [c.points_local for c in shown.values() if c.static and len(c.points_local)]
        if not pts:
            return
        allp = np.concatenate(pts)
        lo = np.minimum(allp.min(0), 0.0).astype(np.float64)
        hi = np.maximum(allp.max(0), 0.0).astype(np.float64)
        centre = (lo + hi) / 2.0
        size = float(max(np.linalg.norm(hi - lo), 1.0))
        back = np.array(CAMERA_DIRECTION) * size
        right = np.cross(-back, (0.0, 0.0, 1.0))
        right /= max(float(np.linalg.norm(right)), 1e-9)
        aim = centre + right * PANEL_SHIFT * size  # the panel covers the right of the page: site to the left
        cam = self.server.initial_camera  # every browser that connects from now on; position first
        cam.position = tuple(aim + back)
        cam.look_at = tuple(aim)
        self._camera_set = True

    def pose_clouds(self, poses: dict[str, np.ndarray]) -> None:
        """Move each posed cloud to T_world_<name> (4, 4); posed clouds without a pose are hidden.
        A cloud whose pose did not change is not sent again (at rest, nothing is)."""
        for name, h in self.clouds.items():
            if self.shown[name].static:
                continue
            T = poses.get(name)
            last = self._poses.get(name)
            if T is None:
                if last is not None:
                    h.visible = False
                    self._poses.pop(name)
                continue
            if last is not None and np.array_equal(last, T):
                continue
            h.position = tuple(T[:3, 3].tolist())
            h.wxyz = matrix_to_wxyz(T[:3, :3])
            if last is None:
                h.visible = True
            self._poses[name] = np.array(T)

    # ------------------------------------------------------------ lines
    def set_pair_lines(self, pairs: Any) -> None:
        """A segment between the closest points of every pair with a finite distance, coloured by its state."""
        segs, cols = [], []
        for p in pairs:
            if not math.isfinite(p.distance_m):
                continue
            segs.append((p.point_a_world, p.point_b_world))
            rgb = STATE_RGB[pair_state(p.distance_m, p.margin_m)]
            cols.append((rgb, rgb))
        self._lines = self._segments("/pairs", self._lines, segs, cols, LINE_THICKNESS_M)

    def set_trail(self, trail_world: np.ndarray) -> None:
        """The TCP trail: (m, 3) positions, world frame, oldest first."""
        step = max(1, int(math.ceil(len(trail_world) / TRAIL_DRAWN)))
        p = trail_world[::-1][::step][::-1]  # keep the newest point
        segs = np.stack([p[:-1], p[1:]], axis=1) if len(p) >= 2 else np.zeros((0, 2, 3))
        self._trail = self._segments("/trail", self._trail, segs, [(TRAIL_RGB, TRAIL_RGB)] * len(segs),
                                     TRAIL_THICKNESS_M)

    def _segments(self, name: str, handle: Any, segs: Any, cols: Any, thickness: float) -> Any:
        if len(segs) == 0:
            if handle is not None:
                handle.visible = False
            return handle
        pts = np.asarray(segs, dtype=np.float32).reshape(-1, 2, 3)
        c = np.asarray(cols, dtype=np.uint8).reshape(-1, 2, 3)
        if handle is None:
            return self.server.scene.add_line_segments(name, pts, c, thickness=thickness)
        handle.points = pts
        handle.colors = c
        handle.visible = True
        return handle

    def set_goal(self, goal_world: tuple[float, float, float] | None) -> None:
        if goal_world is None:
            if self._goal is not None and self._goal_at is not None:
                self._goal.visible = False
            self._goal_at = None
            return
        p = tuple(float(x) for x in goal_world)
        if self._goal is None:
            self._goal = self.server.scene.add_icosphere("/goal", radius=0.08, color=GOAL_RGB, subdivisions=2,
                                                         cast_shadow=False, receive_shadow=False, position=p)
        elif self._goal_at != p:
            self._goal.position = p
            self._goal.visible = True
        self._goal_at = p

    # ------------------------------------------------------------ panel
    def set_text(self, **sections: str) -> None:
        """Panel sections by name (server, pairs, controller, clouds, footer); unchanged ones are not re-sent."""
        for key, text in sections.items():
            h = getattr(self, f"md_{key}")
            if self._text.get(id(h)) != text:
                h.content = text
                self._text[id(h)] = text
