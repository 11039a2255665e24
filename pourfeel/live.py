"""A live view of pours in Rerun: streamed to a viewer, or recorded to ``.rrd`` files.

``--rerun`` on ``pour``, ``collect`` and ``evaluate`` gives a :class:`LiveTarget`; each pour opens
its own recording (:meth:`LiveTarget.open`), a :class:`PourView` that the pour feeds once per
control tick. The view only reads: the snapshot, the feedback reading, the controller's public
state and, in simulation, the cell's MuJoCo poses and the liquid's volumes. Nothing it does
changes a number the pour produces.

What one recording holds, on the ``robot_time`` timeline (the robot's clock, seconds):

* ``/poured/estimate``, ``/poured/reference``, ``/poured/target``, ``/poured/plate`` and, in
  simulation, ``/poured/truth`` [ml]: the feedback estimate the controller closes the loop on, the
  controller's weight reference (while it tracks one), the target, the receiver's F/T plate (its
  Fz tared over the baseline second; where the robot has a plate or a scale) and what has really
  left the source;
* ``/wrist``: the container's tilt [deg] and the commanded wrist velocity [deg/s];
* ``/joint_torques`` [N m]: the seven joint torques (each tick's mean of the 1 kHz samples);
* ``/controller/state`` (0 idle, 1 tilt, 2 PID, 3 return, 4 done) and ``/events`` (a line per
  state change and the result);
* in simulation, ``/cell``: the cell in 3D (the MuJoCo geoms as boxes, capsules and cylinders at
  their poses, the water in the source and in the receiver as cylinders whose height follows
  their volume) at :data:`FRAME_HZ`, and ``/levels``: the water in the source, in the receiver
  and spilled [ml].

Rows are buffered and sent every :data:`FLUSH_S` of wall-clock time, one chunk per entity and one
Rerun call for all (building a chunk costs about the same for one row or hundreds), so the
per-tick cost stays small (``benchmarks/bench_rerun.py`` measures it).

rerun-sdk is an optional extra, imported only here and only when ``--rerun`` is given.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import socket
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np

from pourfeel.errors import PourfeelError
from pourfeel.robot.base import N_JOINTS
from pourfeel.units import newton_to_ml

RERUN_HINT = '--rerun needs rerun-sdk: pip install -e ".[rerun]"'
APPLICATION_ID = "pourfeel"
TIMELINE = "robot_time"
"""The Rerun timeline every row is logged on: the robot's clock [s]."""
VIEWER = "viewer"
"""``--rerun viewer``: start a local Rerun viewer (or use the one already on its port)."""
VIEWER_PORT = 9876
"""Rerun's default gRPC port; ``--rerun viewer`` streams to ``rerun+http://127.0.0.1:9876/proxy``."""
FLUSH_S = 0.1
"""Rows are buffered and sent every this many seconds of wall-clock time: a viewer lags the pour by
at most that (10 ticks on a real arm; a simulated pour runs many times faster than real time,
so each send carries hundreds of ticks)."""
FLUSH_MAX_TICKS = 500
"""... and at the latest after this many ticks."""
FRAME_TICKS = 4
"""A 3D frame every this many ticks (25 Hz at the 100 Hz control rate)."""
FRAME_HZ = 25
CLOSE_TIMEOUT_S = 10.0
"""Longest wait [s] for a viewer to take a closing recording's last rows."""
BASELINE_TICKS = 100
"""Ticks over which the plate's Fz is tared (the controller's 1 s baseline)."""

STATE_NAMES = ("idle", "tilt", "PID", "return", "done")
_GRPC_SCHEMES = ("rerun+http", "rerun+https", "rerun")


def import_rerun() -> Any:
    """The ``rerun`` module, or a PourfeelError with the one-line install hint."""
    try:
        import rerun
        import rerun.blueprint  # noqa: F401 - the layout sent with each recording
        import rerun.chunk  # noqa: F401 - a flush sends its rows as chunks
    except ImportError:
        raise PourfeelError(RERUN_HINT) from None
    return rerun


def _slug(text: str) -> str:
    """``text`` as a file-name part: letters, digits, ``-`` and ``_`` only."""
    return re.sub(r"[^A-Za-z0-9_-]+", "-", text).strip("-") or "pour"


@dataclass(frozen=True)
class LiveTarget:
    """Where pours go: a viewer's gRPC address, one ``.rrd`` file, or a folder of them (one per
    pour). Picklable: worker processes get it and open their pours' recordings themselves."""

    url: str | None = None
    file: str | None = None
    folder: str | None = None
    spawn: bool = False
    """Start the local viewer (:meth:`start`) before the work."""

    def start(self) -> None:
        """Start the local viewer when ``--rerun viewer`` asked for it (in the main process, once,
        before any pour); a viewer already listening on its port is used as it is."""
        if not self.spawn:
            return
        rr = import_rerun()
        try:
            rr.spawn(port=VIEWER_PORT, connect=False, executable_path=_viewer_executable())
        except Exception as exc:  # noqa: BLE001 - the binary missing, no display, ...
            raise PourfeelError(f"--rerun viewer: cannot start the Rerun viewer ({exc}); record to a file "
                                "instead (--rerun FILE.rrd) and open it with `rerun FILE.rrd`") from None

    @contextlib.contextmanager
    def open(self, name: str, stem: str | None = None) -> Iterator[PourView]:
        """One pour's recording, named ``name`` in the viewer; in a folder its file is
        ``<stem>.rrd``. Closed (and a file completed) on leaving, also when the pour raised."""
        rr = import_rerun()
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=str(uuid.uuid4()))
        rec.set_log_time_enabled(False)  # one timeline: the robot's clock
        rec.set_log_tick_enabled(False)
        blueprint = default_blueprint()
        final = tmp = None
        if self.url is not None:
            rec.connect_grpc(self.url, default_blueprint=blueprint)
        else:
            final = Path(self.file) if self.file is not None else Path(self.folder or ".") / f"{_slug(stem or name)}.rrd"
            final.parent.mkdir(parents=True, exist_ok=True)
            tmp = final.with_name(f".{final.name}.{os.getpid()}.part.rrd")
            rec.save(tmp, default_blueprint=blueprint)
        rec.send_recording_name(name)
        view = PourView(rec, network=self.url is not None)
        ok = False
        try:
            yield view
            ok = True
        finally:
            view.close()
            if tmp is not None:
                if ok:
                    os.replace(tmp, final)
                else:  # a pour that raised: keep what it logged, under its own name
                    with contextlib.suppress(OSError):
                        os.replace(tmp, final)


def _viewer_executable() -> str | None:
    """The viewer binary that came with rerun-sdk (its ``rerun_cli`` package), else None (Rerun
    then looks for ``rerun`` on the PATH)."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    for loc in (spec.submodule_search_locations or []) if spec is not None else []:
        exe = Path(loc) / ("rerun.exe" if os.name == "nt" else "rerun")
        if exe.is_file():
            return str(exe)
    return None


def check_target(value: str, *, many: bool, option: str = "--rerun") -> LiveTarget:
    """The :class:`LiveTarget` that ``--rerun value`` names, checked before any work.

    ``value`` is ``viewer`` (a local viewer, started by :meth:`LiveTarget.start`), a viewer's
    address (``rerun+http://HOST:PORT/proxy``; something must listen there), or a path: a file
    ending in ``.rrd`` for a command that pours once (``many`` False), a folder for one that pours
    many times (one ``.rrd`` per pour inside). rerun-sdk missing is the one-line install hint.
    """
    import_rerun()
    if value == VIEWER:
        return LiveTarget(url=f"rerun+http://127.0.0.1:{VIEWER_PORT}/proxy", spawn=True)
    if "://" in value:
        u = urlparse(value)
        if u.scheme not in _GRPC_SCHEMES or not u.hostname:
            raise PourfeelError(f"{option} {value}: not a Rerun viewer address; give viewer, "
                                "rerun+http://HOST:PORT/proxy or a path")
        try:
            port = u.port or VIEWER_PORT
        except ValueError:
            raise PourfeelError(f"{option} {value}: the port is not a number in 1 .. 65535") from None
        try:
            socket.create_connection((u.hostname, port), timeout=2.0).close()
        except OSError as exc:
            raise PourfeelError(f"{option} {value}: no viewer answers at {u.hostname}:{port} "
                                f"({exc.strerror or exc}); start one with `rerun` or use --rerun viewer") from None
        return LiveTarget(url=value)
    from pourfeel.outputs import check_output_dir, check_output_file

    if many:
        if value.lower().endswith(".rrd"):
            raise PourfeelError(f"{option} {value}: this command pours many times; give a folder (one .rrd "
                                "per pour is written inside it)")
        check_output_dir(value, option=option)
        return LiveTarget(folder=value)
    check_output_file(value, option=option, suffixes=(".rrd",))
    return LiveTarget(file=value)


def maybe_open(target: LiveTarget | None, name: str, stem: str | None = None) -> contextlib.AbstractContextManager:
    """``target.open(name, stem)``, or a context giving None when there is no target."""
    return target.open(name, stem) if target is not None else contextlib.nullcontext(None)


def default_blueprint() -> Any:
    """The viewer layout sent with each recording: the time series on the left, the cell in 3D,
    the liquid's levels and the events on the right."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/poured", name="poured [ml]"),
                rrb.TimeSeriesView(origin="/wrist", name="wrist [deg, deg/s]"),
                rrb.TimeSeriesView(origin="/joint_torques", name="joint torques [N m]"),
            ),
            rrb.Vertical(
                rrb.Spatial3DView(origin="/cell", name="cell"),
                rrb.TimeSeriesView(origin="/levels", name="liquid [ml]"),
                rrb.TimeSeriesView(origin="/controller", name="controller state"),
                rrb.TextLogView(origin="/events", name="events"),
            ),
        ),
        collapse_panels=True,
    )


# ------------------------------------------------------------------------------------- the view

_SCALARS = {  # entity -> (legend names, colours); a list of names: one entity, several series
    "poured/estimate": ("estimate", [(31, 119, 180)]),
    "poured/reference": ("reference", [(255, 127, 14)]),
    "poured/target": ("target", [(120, 120, 120)]),
    "poured/plate": ("F/T plate", [(44, 160, 44)]),
    "poured/truth": ("left the source (truth)", [(214, 39, 40)]),
    "wrist": (["tilt [deg]", "command [deg/s]"], [(148, 103, 189), (140, 86, 75)]),
    "controller/state": ("state (0 idle, 1 tilt, 2 PID, 3 return, 4 done)", [(90, 90, 90)]),
    "levels": (["source", "receiver", "spilled"], [(31, 119, 180), (44, 160, 44), (214, 39, 40)]),
}
_POURED = ("poured/estimate", "poured/reference", "poured/target", "poured/plate", "poured/truth")
ENTITIES = (*_POURED, "wrist", "joint_torques", "controller/state", "events")
"""Entity paths every recording has; in simulation also :data:`CELL_ENTITIES`."""
CELL_ENTITIES = ("levels", "cell/arm/capsules", "cell/arm/cylinders", "cell/arm/boxes", "cell/water")


class PourView:
    """One pour's recording; feed it :meth:`begin`, then :meth:`tick` (or
    :meth:`controller_tick`, the shape of :data:`~pourfeel.control.controller.TickCallback`)
    every control tick, then :meth:`end` with the result."""

    def __init__(self, rec: Any, *, flush_s: float = FLUSH_S, frame_ticks: int = FRAME_TICKS,
                 network: bool = False):
        self.rr = import_rerun()
        self.rec = rec
        self.network = network
        """Streaming to a viewer: closing waits at most :data:`CLOSE_TIMEOUT_S` for it."""
        self.flush_s = float(flush_s)
        self.frame_ticks = int(frame_ticks)
        self._next_flush = time.monotonic() + self.flush_s
        self.ticks = 0
        """Ticks fed so far."""
        self.frames = 0
        """3D frames logged so far."""
        self._t: list[float] = []
        self._rows: list[tuple[float, ...]] = []
        self._tau: list[np.ndarray] = []
        self._ft: list[float] = []
        self._frames: list[tuple[np.ndarray, ...]] = []
        self._chunks: list[Any] = []
        self._state = -1
        self._target_ml = self._source_ml = math.nan
        self._fz_sum = 0.0
        self._fz_n = 0
        self._cell: Any = None
        self._scene: _Scene | None = None
        self._closed = False

    # -- set-up -------------------------------------------------------------------------------

    def begin(self, *, cell: Any = None, target_ml: float | None = None, source_ml: float | None = None,
              feedback: str = "", robot: str = "") -> None:
        """Static parts: the series' names and colours, the pour's parameters, and with a
        simulated ``cell`` its fixed geometry."""
        rr, rec = self.rr, self.rec
        self._target_ml = math.nan if target_ml is None else float(target_ml)
        self._source_ml = math.nan if source_ml is None else float(source_ml)
        for path, (names, colors) in _SCALARS.items():
            if path == "poured/estimate" and feedback:
                names = f"estimate ({feedback})"
            rec.log(path, rr.SeriesLines(names=names, colors=colors), static=True)
        rec.log("joint_torques", rr.SeriesLines(names=[f"joint {i + 1}" for i in range(N_JOINTS)]), static=True)
        what = ", ".join(p for p in (
            f"feedback {feedback}" if feedback else "", robot,
            f"source {source_ml:g} ml" if source_ml is not None else "",
            f"target {target_ml:g} ml" if target_ml is not None else "") if p)
        rec.log("events", rr.TextLog(f"pour: {what}" if what else "pour"), static=True)
        if cell is not None:
            self._cell = cell
            self._scene = _Scene(rr, rec, cell)

    # -- per tick -----------------------------------------------------------------------------

    def controller_tick(self, snap: Any, reading: Any, controller: Any) -> None:
        """A :data:`~pourfeel.control.controller.TickCallback`: one tick of a controlled pour."""
        self.tick(snap, estimate_n=reading.value_n, reference_n=controller.reference_n,
                  state=int(controller.state), command=controller.command, controller=controller)

    def tick(self, snap: Any, *, estimate_n: float = math.nan, reference_n: float = math.nan,
             state: int = 0, command: float = math.nan, controller: Any = None) -> None:
        """One control tick: buffer its row, every :attr:`frame_ticks` the cell's poses; every
        :attr:`flush_s` of wall time (or :data:`FLUSH_MAX_TICKS` ticks) send the buffer."""
        t = float(snap.t)
        if state != self._state:
            self._event(t, state, controller)
        plate = math.nan
        if len(snap.ft):
            fz = float(snap.ft[-1, 2])
            if state == 0 and self._fz_n < BASELINE_TICKS:
                self._fz_sum += fz
                self._fz_n += 1
            plate = newton_to_ml(fz - self._fz_sum / self._fz_n) if self._fz_n else math.nan
        cell = self._cell
        truth = newton_to_ml(cell.poured_n_true(self._source_ml)) if cell is not None else math.nan
        self._t.append(t)
        self._rows.append((newton_to_ml(estimate_n), newton_to_ml(reference_n), self._target_ml, plate, truth,
                           math.degrees(snap.tilt), math.degrees(command), float(state)))
        tau = snap.tau
        self._tau.append(tau.mean(axis=0) if len(tau) else np.full(N_JOINTS, np.nan))
        if self._scene is not None and self.ticks % self.frame_ticks == 0:
            self._ft.append(t)
            self._frames.append(self._scene.poses())
            self.frames += 1
        self.ticks += 1
        if len(self._t) >= FLUSH_MAX_TICKS or time.monotonic() >= self._next_flush:
            self.flush()

    def _event(self, t: float, state: int, controller: Any) -> None:
        self._state = state
        name = STATE_NAMES[state] if 0 <= state < len(STATE_NAMES) else str(state)
        text = f"state {state} ({name})"
        if controller is not None and state >= 3 and getattr(controller, "outcome", None) is not None:
            text += f": {controller.outcome} ({controller.detail})"
        elif controller is not None and state == 2 and controller.onset_tilt == controller.onset_tilt:
            text += f": onset at {math.degrees(controller.onset_tilt):.1f} deg"
        self.rec.set_time(TIMELINE, duration=t)
        self.rec.log("events", self.rr.TextLog(text))

    def _send(self, path: str, t: np.ndarray, columns: Any) -> None:
        """Queue one entity's rows (times ``t``) as a chunk; :meth:`flush` sends the queue."""
        self._chunks.append(self.rr.chunk.Chunk.from_columns(
            path, [self.rr.TimeColumn(TIMELINE, duration=t)], columns))

    def flush(self) -> None:
        """Send the buffered rows: one chunk per entity (a series' NaN rows left out), all in one
        Rerun call."""
        rr = self.rr
        self._next_flush = time.monotonic() + self.flush_s
        if self._t:
            t = np.asarray(self._t)
            rows = np.asarray(self._rows)
            for j, path in enumerate(_POURED):
                col = rows[:, j]
                keep = np.isfinite(col)
                if keep.all():
                    self._send(path, t, rr.Scalars.columns(scalars=col))
                elif keep.any():
                    self._send(path, t[keep], rr.Scalars.columns(scalars=col[keep]))
            n = len(t)
            self._send("wrist", t, rr.Scalars.columns(scalars=rows[:, 5:7].reshape(-1)).partition([2] * n))
            self._send("controller/state", t, rr.Scalars.columns(scalars=rows[:, 7]))
            tau = np.asarray(self._tau)
            self._send("joint_torques", t, rr.Scalars.columns(scalars=tau.reshape(-1)).partition([N_JOINTS] * n))
            self._t.clear()
            self._rows.clear()
            self._tau.clear()
        if self._frames:
            self._scene.send(self, np.asarray(self._ft), self._frames)  # type: ignore[union-attr]
            self._ft.clear()
            self._frames.clear()
        if self._chunks:
            self.rec.send_chunks(self._chunks)
            self._chunks = []

    # -- the end ------------------------------------------------------------------------------

    def end(self, result: dict[str, Any] | None = None) -> None:
        """Send what is buffered; with a simulated cell a last frame (the liquid settled, every
        drop landed); the result as an event."""
        t = None
        if self._scene is not None:
            t = float(self._cell.t)
            self._ft.append(t)
            self._frames.append(self._scene.poses())
            self.frames += 1
        self.flush()
        if result:
            keys = ("outcome", "target_ml", "poured_ml", "error_ml", "estimate_ml", "spilled_ml")
            text = ", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}"
                             for k, v in ((k, result.get(k)) for k in keys) if v is not None)
            if t is not None:
                self.rec.set_time(TIMELINE, duration=t)
            self.rec.log("events", self.rr.TextLog(f"result: {text}"))

    def close(self) -> None:
        """Send what is left and close the recording (a file gets its footer)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.flush()
        finally:
            try:
                # a viewer that went away must not hang the command: the pours' results matter more
                self.rec.flush(timeout_sec=CLOSE_TIMEOUT_S if self.network else math.inf)
            except Exception:  # noqa: BLE001 - rerun raises on the timeout
                if not self.network:
                    raise
            finally:
                self.rec.disconnect()


# ------------------------------------------------------------------------------------ the cell

_MJ_SPHERE, _MJ_CAPSULE, _MJ_ELLIPSOID, _MJ_CYLINDER, _MJ_BOX, _MJ_MESH = 2, 3, 4, 5, 6, 7
"""mujoco.mjtGeom values."""
_SHAPE = {_MJ_BOX: "boxes", _MJ_MESH: "boxes", _MJ_CAPSULE: "capsules", _MJ_CYLINDER: "cylinders",
          _MJ_SPHERE: "ellipsoids", _MJ_ELLIPSOID: "ellipsoids"}
"""Geom type -> the Rerun shape drawn for it (a mesh as its bounding box)."""
_WATER = (70, 130, 230, 200)


class _Scene:
    """The simulated cell's geoms, one entity per shape: the fixed ones (welded to the world)
    logged once, the moving ones (the arm, the gripper, the cup) at every frame; and the water in
    the two containers."""

    def __init__(self, rr: Any, rec: Any, cell: Any):
        import mujoco

        self.rr, self.rec, self.cell, self.mujoco = rr, rec, cell, mujoco
        m, d = cell.model, cell.data
        self.m, self.d = m, d
        groups: dict[tuple[bool, str], list[int]] = {}
        for g in range(m.ngeom):
            kind = _SHAPE.get(int(m.geom_type[g]))
            if kind is None or m.geom_rgba[g, 3] == 0.0:
                continue
            moving = int(m.body_weldid[m.geom_bodyid[g]]) != 0
            groups.setdefault((moving, kind), []).append(g)
        self._colors = np.clip(np.round(m.geom_rgba * 255), 0, 255).astype(np.uint8)
        self.moving = {k: np.array(v) for (mv, k), v in groups.items() if mv}
        # the moving geoms in one index (one copy per frame), each shape a slice of it
        self._all = np.concatenate(list(self.moving.values())) if self.moving else np.zeros(0, int)
        self._slices: dict[str, slice] = {}
        k = 0
        for kind, g in self.moving.items():
            self._slices[kind] = slice(k, k + len(g))
            k += len(g)
        self._all_local = (np.concatenate([self._local(kind, g) for kind, g in self.moving.items()])
                           if self.moving else np.zeros((0, 3)))
        for (mv, kind), gs in groups.items():
            g = np.array(gs)
            # static data shadows temporal data of the same component: the moving shapes' static
            # part is their sizes and colours only, their poses come with every frame
            pos, quat = (None, None) if mv else self._pose(kind, g)
            rec.log(f"cell/{'arm' if mv else 'fixed'}/{kind}", self._full(kind, g, pos, quat), static=True)
        self._cup_site = m.site("cup_frame").id
        self._container = cell.container
        rc = cell.cell.receiver
        self._recv = np.array([*cell.location_xy, float(cell.cell.receiver_bottom_z)])
        self._recv_r = float(rc.inner_radius)
        rec.log("cell/water", rr.Cylinders3D.from_fields(
            radii=[float(cell.container.params.inner_radius_m), self._recv_r], colors=[_WATER, _WATER],
            fill_mode="solid"), static=True)

    @staticmethod
    def _quats(xmat: np.ndarray) -> np.ndarray:
        """Rotation matrices (n, 9), row-major -> Rerun quaternions (n, 4), x y z w: each component
        from the diagonal, its sign from the off-diagonal pair; near a half turn (w ~ 0, where
        those signs vanish) MuJoCo's own conversion."""
        m = xmat.reshape(-1, 9)
        m00, m11, m22 = m[:, 0], m[:, 4], m[:, 8]
        q = 0.5 * np.sqrt(np.maximum(0.0, np.stack([1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
                                                     1 - m00 - m11 + m22, 1 + m00 + m11 + m22], axis=1)))
        q[:, 0] = np.copysign(q[:, 0], m[:, 7] - m[:, 5])
        q[:, 1] = np.copysign(q[:, 1], m[:, 2] - m[:, 6])
        q[:, 2] = np.copysign(q[:, 2], m[:, 3] - m[:, 1])
        for i in np.flatnonzero(q[:, 3] < 0.1):
            import mujoco

            wxyz = np.empty(4)
            mujoco.mju_mat2Quat(wxyz, np.ascontiguousarray(m[i], dtype=float))
            q[i] = (*wxyz[1:], wxyz[0])
        return q

    def _local(self, kind: str, g: np.ndarray) -> np.ndarray:
        """Where Rerun's shape sits in each geom's frame (n, 3): a capsule starts at one end, a
        mesh's box is centred on its bounding box; the rest on the geom's origin."""
        m = self.m
        out = np.zeros((len(g), 3))
        if kind == "capsules":  # Rerun's capsule runs from its translation along +z
            out[:, 2] = -m.geom_size[g, 1]
        elif kind == "boxes":
            out[:] = np.where((m.geom_type[g] == _MJ_MESH)[:, None], m.geom_aabb[g, :3], 0.0)
        return out

    @classmethod
    def _place(cls, xpos: np.ndarray, xmat: np.ndarray, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World positions (..., 3) and rotations (..., 9) of geoms -> the shapes' positions (n, 3)
        and quaternions (n, 4)."""
        rot = xmat.reshape(-1, 3, 3)
        pos = xpos.reshape(-1, 3) + np.einsum("nij,nj->ni", rot, np.broadcast_to(local, xpos.shape).reshape(-1, 3))
        return pos, cls._quats(rot.reshape(-1, 9))

    def _pose(self, kind: str, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The shapes of geoms ``g`` now: positions and rotations."""
        return self._place(self.d.geom_xpos[g], self.d.geom_xmat[g], self._local(kind, g))

    def _full(self, kind: str, g: np.ndarray, pos: np.ndarray | None, quat: np.ndarray | None) -> Any:
        """The shapes' sizes and colours, and with ``pos`` their poses."""
        rr, m = self.rr, self.m
        size, colors = m.geom_size[g], self._colors[g]
        if kind == "capsules":
            return rr.Capsules3D.from_fields(lengths=2 * size[:, 1], radii=size[:, 0], translations=pos,
                                             quaternions=quat, colors=colors, fill_mode="solid")
        if kind == "cylinders":
            return rr.Cylinders3D.from_fields(lengths=2 * size[:, 1], radii=size[:, 0], centers=pos,
                                              quaternions=quat, colors=colors, fill_mode="solid")
        if kind == "boxes":
            half = np.where((m.geom_type[g] == _MJ_MESH)[:, None], m.geom_aabb[g, 3:], size)
            return rr.Boxes3D.from_fields(half_sizes=half, centers=pos, quaternions=quat, colors=colors,
                                          fill_mode="solid")
        half = np.where((m.geom_type[g] == _MJ_SPHERE)[:, None], size[:, :1].repeat(3, 1), size)
        return rr.Ellipsoids3D.from_fields(half_sizes=half, centers=pos, quaternions=quat, colors=colors,
                                           fill_mode="solid")

    def poses(self) -> tuple[Any, ...]:
        """This instant, raw (converted for Rerun when sent): the moving geoms' positions and
        rotations, the cup's, and the water in the source, in the receiver and spilled [m^3]."""
        d, lq = self.d, self.cell.liquid
        c = self._cup_site
        return (d.geom_xpos[self._all], d.geom_xmat[self._all], d.site_xpos[c].copy(), d.site_xmat[c].copy(),
                float(lq.source_volume), float(lq.received_volume), float(lq.spilled_volume))

    def send(self, view: PourView, t: np.ndarray, frames: list[tuple[Any, ...]]) -> None:
        """Send buffered :meth:`poses` (taken at times ``t``): one chunk per entity."""
        rr = self.rr
        n = len(t)
        xpos = np.stack([f[0] for f in frames])  # (frames, geoms, 3)
        xmat = np.stack([f[1] for f in frames])
        pos, quat = self._place(xpos, xmat, self._all_local)
        pos, quat = pos.reshape(n, -1, 3), quat.reshape(n, -1, 4)
        arch = {"capsules": (rr.Capsules3D, "translations"), "cylinders": (rr.Cylinders3D, "centers"),
                "boxes": (rr.Boxes3D, "centers"), "ellipsoids": (rr.Ellipsoids3D, "centers")}
        for kind, sl in self._slices.items():
            cls, where = arch[kind]
            cols = cls.columns(**{where: pos[:, sl].reshape(-1, 3)}, quaternions=quat[:, sl].reshape(-1, 4))
            view._send(f"cell/arm/{kind}", t, cols.partition([sl.stop - sl.start] * n))
        vol = np.array([f[4:7] for f in frames])  # source, receiver, spilled [m^3]
        # the source's water as the column it would stand at upright, along the cup's axis
        h_src = np.array([float(self._container.upright_fill_height(v)) if v > 0.0 else 0.0 for v in vol[:, 0]])
        h_rec = vol[:, 1] / (math.pi * self._recv_r ** 2)
        site = np.stack([f[2] for f in frames])
        smat = np.stack([f[3] for f in frames])
        axis = smat.reshape(n, 3, 3)[:, :, 2]
        centres = np.stack([site + axis * (0.5 * h_src)[:, None],
                            self._recv + np.outer(0.5 * h_rec, (0.0, 0.0, 1.0))], axis=1)
        quats = np.stack([self._quats(smat), np.tile((0.0, 0.0, 0.0, 1.0), (n, 1))], axis=1)
        view._send("cell/water", t, rr.Cylinders3D.columns(
            lengths=np.stack([h_src, h_rec], axis=1).reshape(-1), centers=centres.reshape(-1, 3),
            quaternions=quats.reshape(-1, 4)).partition([2] * n))
        view._send("levels", t, rr.Scalars.columns(scalars=(vol * 1e6).reshape(-1)).partition([3] * n))


__all__ = ["APPLICATION_ID", "CELL_ENTITIES", "ENTITIES", "RERUN_HINT", "TIMELINE", "VIEWER", "LiveTarget",
           "PourView", "check_target", "default_blueprint", "import_rerun", "maybe_open"]
