"""The viser presenter: a viewport that shows one run's layers at one step. A view, no algorithm.

A run kind draws itself through a *layers* object (:class:`Layers`: the visual route layers of
:mod:`app.scene_route`, the SLAM layers of :mod:`app.scene_slam`), chosen by the kind's
adapter (:mod:`app.kinds`). The presenter keeps the layers of what it shows: showing another
key (another map, another SLAM run) clears the scene and makes new layers; showing another
step only changes properties. The helpers here (particle colours, trail segments, poses) are
shared by every kind's layers. Positions are local metres (x east, y north, z up).

Every viewer of the viser server sees the presenter's current run and step.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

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


class Layers(Protocol):
    """What a run kind draws in the scene (one object per key the presenter shows)."""

    def show(self, run_id: str, store: RunStore, k: int, capacity: int) -> int:
        """Show step ``k`` of run ``run_id`` (``capacity``: the steps the run will have);
        returns the number of particles shown."""
        ...

    def look_at(self, store: RunStore) -> None:
        """Point the cameras at what the run covers (when the layers are new)."""
        ...


class Presenter:
    """Owns a :class:`viser.ViserServer` and the layers of the run it shows."""

    def __init__(self, host: str, port: int) -> None:
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.gui.configure_theme(
            show_share_button=False, show_logo=False, control_width="small"
        )
        self.server.scene.set_up_direction("+z")
        self._lock = threading.Lock()
        self._key: str | None = None
        self._layers: Layers | None = None
        self._run_id: str | None = None
        self._step: int | None = None
        self._n = 0

    @property
    def port(self) -> int:
        """The port viser actually listens on (it moves off a busy one)."""
        return int(self.server.get_port())

    def shown(self) -> Shown:
        with self._lock:
            return Shown(self._run_id, self._step, self._n)

    @property
    def layers(self) -> Layers | None:
        """The layers of what the scene shows now (None before the first step)."""
        return self._layers

    def stop(self) -> None:
        self.server.stop()

    def show(
        self,
        key: str,
        make_layers: Callable[[viser.ViserServer], Layers],
        run_id: str,
        store: RunStore,
        k: int,
        capacity: int,
    ) -> Shown:
        """Show step ``k`` of run ``run_id`` with the layers of ``key`` (made by
        ``make_layers`` and the scene cleared first when ``key`` is not the one shown)."""
        with self._lock:
            fresh = key != self._key or self._layers is None
            if fresh:
                if self._layers is not None:
                    self.server.scene.reset()
                self._layers = make_layers(self.server)
                self._key = key
            assert self._layers is not None
            self._n = self._layers.show(run_id, store, k, capacity)
            if fresh:
                self._layers.look_at(store)
            self._run_id = run_id
            self._step = k
            return Shown(run_id, k, self._n)


def free_port() -> int:
    """A TCP port of 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def record_steps(
    n: int, show: Callable[[Presenter, int], None], out_path: Path, fps: float, max_frames: int
) -> int:
    """Write a ``.viser`` recording of the ``n`` steps a ``show(presenter, k)`` draws.

    A private viser server on a free loopback port replays the steps (at most ``max_frames``,
    evenly chosen) through a :class:`Presenter`, ``1 / fps`` seconds apart, so the live view is
    left alone. Returns the number of frames recorded; the file is written atomically.
    """
    if n == 0:
        raise ValueError("the run has no steps to record")
    steps = np.unique(np.linspace(0, n - 1, min(n, max_frames)).round().astype(int))
    p = Presenter("127.0.0.1", free_port())
    try:
        show(p, int(steps[0]))
        serializer = p.server.get_scene_serializer()
        for k in steps:
            show(p, int(k))
            serializer.insert_sleep(1.0 / fps)
        data = serializer.serialize()
    finally:
        p.stop()
    tmp = out_path.with_name(f".{out_path.name}.partial")
    tmp.write_bytes(data)
    tmp.replace(out_path)
    return len(steps)
