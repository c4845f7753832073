"""What the 3-D scenes share: a viewport that shows one run's layers at one step. A view, no
algorithm.

A run kind draws itself through a *layers* object (:class:`Layers`: the visual route layers of
:mod:`app.scene_route`, the SLAM layers of :mod:`app.scene_slam`), chosen by the kind's
adapter (:mod:`app.kinds`). A :class:`Viewport` keeps the layers of what it shows: showing another
key (another map, another SLAM run) clears the scene and makes new layers; showing another
step only changes properties. The helpers here (particle colours, trail segments, poses) are
shared by every kind's layers. Positions are local metres (x east, y north, z up).

Each browser tab has a view of its own (:mod:`app.scene_views`, with the presenter that owns
the viser server): its run, its step and its camera, drawn in its own viser client's scene; a
server-wide scene is only drawn for recordings (:func:`record_steps`, on a private server).
"""

from __future__ import annotations

import socket
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import viser
import viser.transforms

from vizloc.run.store import RunStore

_LOW = np.array([30, 40, 120], dtype=np.float64)  # weight 0
_HIGH = np.array([255, 210, 0], dtype=np.float64)  # the heaviest particle


@dataclass(frozen=True)
class Shown:
    """What the scene shows now."""

    run_id: str | None
    step: int | None
    n_particles: int


def weight_colors(log_w: np.ndarray) -> np.ndarray:
    """``(N, 3)`` uint8 colours of particles from their log weights ``(N,)``."""
    lw = np.asarray(log_w, dtype=np.float64)
    w = np.exp(lw - np.max(lw)) if lw.size else lw
    t = np.sqrt(np.clip(w, 0.0, 1.0))[:, None]  # sqrt: light particles stay visible
    return np.rint(_LOW + t * (_HIGH - _LOW)).astype(np.uint8)


def camera_wxyz(yaw_rad: float) -> tuple[float, float, float, float]:
    """Orientation of a forward camera (x right, y down, z forward) on a vehicle at ``yaw``."""
    c, s = float(np.cos(yaw_rad)), float(np.sin(yaw_rad))
    r_world_cam = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
    w, x, y, z = viser.transforms.SO3.from_matrix(r_world_cam).wxyz
    return float(w), float(x), float(y), float(z)


def yaw_wxyz(yaw_rad: float) -> tuple[float, float, float, float]:
    """Quaternion ``(w, x, y, z)`` of a turn by ``yaw_rad`` about +z (counter-clockwise)."""
    return (float(np.cos(yaw_rad / 2)), 0.0, 0.0, float(np.sin(yaw_rad / 2)))


def segments(xy: np.ndarray, z: float) -> np.ndarray:
    """``(max(P-1, 1), 2, 3)`` consecutive segments through ``(P, 2)`` points."""
    p = np.concatenate([xy, np.full((len(xy), 1), z)], axis=1)
    if len(p) < 2:
        p = np.repeat(p[:1], 2, axis=0)
    return np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)


def collapsed(full: np.ndarray, k: int) -> np.ndarray:
    """Segments of ``full`` up to step ``k``; later ones collapsed onto point k."""
    out = full.copy()
    if k < len(out):
        tip = full[max(k - 1, 0), 1] if k > 0 else full[0, 0]
        out[k:] = tip
    return out


TRAIL_CHUNK = 256  # segments per line-segments node of a ChunkedTrail


class ChunkedTrail:
    """A trail of fixed segments (one per step) drawn up to a step, as nodes of
    :data:`TRAIL_CHUNK` segments each: showing step ``k`` draws the chunks before ``k``'s whole,
    ``k``'s own collapsed after ``k`` (:func:`collapsed`) and hides the chunks after it. A
    step then sends one chunk's points and the visibility of the chunks it crossed, not the
    whole trail (a 10,000-step run's trail is 240 kB of points). ``set_full`` replaces the
    segments (a live run grew); chunks are re-sent only where they changed."""

    def __init__(
        self,
        scene: viser.SceneApi,
        name: str,
        full: np.ndarray,
        color: tuple[int, int, int],
        thickness: float,
    ) -> None:
        self.full = full
        self._nodes: list[viser.LineSegmentsHandle] = []
        self._sent: list[np.ndarray | None] = []  # the points each node has, None: hidden
        for i in range(0, max(len(full), 1), TRAIL_CHUNK):
            self._nodes.append(
                scene.add_line_segments(
                    f"{name}/{i // TRAIL_CHUNK:05d}",
                    full[i : i + TRAIL_CHUNK],
                    color,
                    thickness=thickness,
                    thickness_units="screen",
                    visible=False,
                )
            )
            self._sent.append(None)

    def set_full(self, full: np.ndarray) -> None:
        """New segments of the same count (the known part of a growing run)."""
        if full.shape != self.full.shape:
            raise ValueError("a trail keeps its segment count")
        self.full = full

    def show(self, k: int) -> None:
        """Draw the segments up to step ``k``; the later ones are not drawn."""
        here = collapsed(self.full, k)
        c = min(k, len(self.full)) // TRAIL_CHUNK
        for i, node in enumerate(self._nodes):
            part = None if i > c else here[i * TRAIL_CHUNK : (i + 1) * TRAIL_CHUNK]
            sent = self._sent[i]
            if part is None:
                if sent is not None:
                    node.visible = False
                    self._sent[i] = None
                continue
            if sent is None or not np.array_equal(sent, part):
                node.points = part
                self._sent[i] = part  # what the node has (kept while unchanged)
            if sent is None:
                node.visible = True

    def drawn(self) -> np.ndarray:
        """All segments as drawn now, the hidden ones collapsed onto the last drawn point
        (what :func:`collapsed` gives for the step shown)."""
        parts = [p for p in self._sent if p is not None]
        if not parts:
            return np.repeat(self.full[:1, :1], len(self.full), axis=0).repeat(2, axis=1)
        shown = np.concatenate(parts)
        tip = shown[-1, 1]
        rest = np.broadcast_to(tip, (len(self.full) - len(shown), 2, 3))
        return np.concatenate([shown, rest]).astype(np.float32)


class SceneTarget(Protocol):
    """Where layers draw: the server's scene (every client; recordings) or one client's
    (:class:`viser.ViserServer` and :class:`viser.ClientHandle` both are one)."""

    @property
    def scene(self) -> viser.SceneApi: ...

    def atomic(self) -> AbstractContextManager[None]: ...


@dataclass(frozen=True)
class Focus:
    """Where the camera modes look (:mod:`app.scene_views`): the estimate of the shown step,
    the vehicle's size (the follow camera's unit) and the camera that frames the whole run."""

    x_m: float
    y_m: float
    yaw_rad: float
    scale_m: float
    overview: tuple[tuple[float, float, float], tuple[float, float, float]]  # position, look_at


@dataclass(frozen=True)
class LegendEntry:
    """One line of a view's legend: a layer's name and its colour (CSS), or a ramp."""

    name: str
    color: str
    ramp: str | None = None  # the colour at the other end of a ramp (particles by weight)


def css(rgb: tuple[int, int, int]) -> str:
    """``#rrggbb`` of an RGB triple."""
    return "#{:02x}{:02x}{:02x}".format(*rgb)


WEIGHT_LEGEND = LegendEntry("particles, light → heavy", "#1e2878", "#ffd200")  # _LOW → _HIGH


class Layers(Protocol):
    """What a run kind draws in a scene (one object per key a viewport shows)."""

    def show(self, run_id: str, store: RunStore, k: int, capacity: int) -> int:
        """Show step ``k`` of run ``run_id`` (``capacity``: the steps the run will have);
        returns the number of particles shown."""
        ...

    def focus(self) -> Focus:
        """Where the cameras look at the step shown last."""
        ...

    def legend(self) -> list[LegendEntry]:
        """The layers drawn, with their colours."""
        ...


@runtime_checkable
class Declutters(Protocol):
    """Layers with clutter that a camera following the estimate hides (the key-frame frustums
    of a visual map); the view tells them its camera mode after each draw."""

    def declutter(self, on: bool) -> None: ...


class Viewport:
    """One scene (a :class:`SceneTarget`) and the layers of what it shows.

    Showing another key (another map, another SLAM run) clears the scene and makes new
    layers; showing another step only changes properties. Not thread-safe: its owner
    serialises the calls (:class:`Presenter`, :class:`app.scene_views.View`).
    """

    def __init__(self, target: SceneTarget) -> None:
        self.target = target
        self.key: str | None = None
        self.layers: Layers | None = None
        self.fresh = False  # the last show made new layers
        self.shown = Shown(None, None, 0)

    def show(
        self,
        key: str,
        make_layers: Callable[[SceneTarget], Layers],
        run_id: str,
        store: RunStore,
        k: int,
        capacity: int,
    ) -> Shown:
        """Show step ``k`` of run ``run_id`` with the layers of ``key`` (made by
        ``make_layers`` and the scene cleared first when ``key`` is not the one shown)."""
        self.fresh = key != self.key or self.layers is None
        if self.fresh:
            if self.layers is not None:
                self.target.scene.reset()
            self.layers = make_layers(self.target)
            self.key = key
        assert self.layers is not None
        n = self.layers.show(run_id, store, k, capacity)
        self.shown = Shown(run_id, k, n)
        return self.shown


class SceneView(Protocol):
    """What a kind's layers are shown through: a tab's :class:`Viewport`, or the presenter's
    server-wide scene (:class:`app.scene_views.Presenter`)."""

    def show(
        self,
        key: str,
        make_layers: Callable[[SceneTarget], Layers],
        run_id: str,
        store: RunStore,
        k: int,
        capacity: int,
    ) -> Shown: ...


def free_port() -> int:
    """A TCP port of 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def new_server(host: str, port: int) -> viser.ViserServer:
    """A viser server as the dashboard uses it: no share button or logo, z up."""
    server = viser.ViserServer(host=host, port=port, verbose=False)
    server.gui.configure_theme(show_share_button=False, show_logo=False, control_width="small")
    server.scene.set_up_direction("+z")
    server.scene.configure_default_lights(enabled=True, cast_shadow=False)
    return server


RECORD_FPS = 8.0  # frames per second of a run's .viser recording


def record_steps(
    n: int, show: Callable[[SceneView, int], None], out_path: Path, fps: float, max_frames: int
) -> int:
    """Write a ``.viser`` recording of the ``n`` steps a ``show(view, k)`` draws.

    A private viser server on a free loopback port replays the steps (at most ``max_frames``,
    evenly chosen) into its server-wide scene (a :class:`Viewport`), ``1 / fps`` seconds apart,
    so the live views are left alone; its initial camera frames the run. Returns the number of
    frames recorded; the file is written atomically.
    """
    if n == 0:
        raise ValueError("the run has no steps to record")
    steps = np.unique(np.linspace(0, n - 1, min(n, max_frames)).round().astype(int))
    server = new_server("127.0.0.1", free_port())
    try:
        view = Viewport(server)
        show(view, int(steps[0]))
        if view.layers is not None:
            cam = server.initial_camera
            cam.position, cam.look_at = view.layers.focus().overview
        serializer = server.get_scene_serializer()
        for k in steps:
            show(view, int(k))
            serializer.insert_sleep(1.0 / fps)
        data = serializer.serialize()
    finally:
        server.stop()
    tmp = out_path.with_name(f".{out_path.name}.partial")
    tmp.write_bytes(data)
    tmp.replace(out_path)
    return len(steps)
