"""Digital twin of the washer cell: where every physical part is, and what the cameras would see.

The twin holds the hidden truth that the cell must discover through its sensors: each washer's position on
the feeder surface, its true orientation (teeth toward the camera or not) and its tooth defects. Device
simulators act on it (feeder motions move and re-orient washers, the gripper takes and drops them) and the
cameras render it; the vision pipeline, not the twin, decides what to pick.

Every part is in exactly one place at any time: ``hopper``, ``surface``, ``gripper``, ``pallet`` (a slot),
``reject_bin``, ``purged`` (out through the purge gate) or ``floor`` (dropped somewhere else: lost).
``conservation()`` checks that nothing appears or disappears.

Feeder physics
--------------
Washers are rigid discs of the recipe's outer diameter inside the surface's four walls. A surface part lies
on ``layer`` 0 (the plate) or on top of others (``PILED``: in a pile). :func:`settle_discs` resolves them in
vectorised form (numpy over all pairs, relaxation sweeps until nothing overlaps, at most 200): discs on the
plate do not overlap (beyond ``OVERLAP_TOL_MM``) and everything stays inside the walls; a disc that finds no
room in a jam climbs onto the others, and a piled one with nothing beneath it falls onto the plate.
Conveying towards a wall (feed or flip forward / backward) drives the washers into it: a washer driven at
least ``climb_overlap_frac`` of a diameter into one that the wall stops rides up onto it, so washers pushed
against the front wall pile up as on a real feeder. Every motion shakes the piles down first (their washers
are driven again, and pile up again only where they are still pushed into a wall): feeding backward,
flipping and purging away from the front wall clear them; purge runs the surface backwards with the gate
open and the washers that cross the rear edge leave.

Frames
------
* Feeder plane: mm, origin at the rear-left corner of the usable surface, +x along the feed direction
  (towards the front wall), +y across; the surface is ``surface_mm`` wide. Parts lie at z = 0.
* Robot world frame: mm and V+ yaw-pitch-roll; the feeder plane sits at ``feeder_frame`` in it.
* The feeder camera maps the feeder plane to pixels through ``calibration`` (``feeder_mm_to_pixel``).

The twin is thread-safe (one lock): simulators running in threads or serving separate processes through
``serve_twin`` call it concurrently.
"""

from __future__ import annotations

import itertools
import math
import threading
from collections import Counter
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from sim_adapters.render import (
    Lighting,
    ToothDefect,
    WasherGeometry,
    WasherPose,
    render_closeup,
    render_empty_fixture,
    render_feeder,
)
from sim_adapters.sim_cpu import SimCpu, metered
from sim_adapters.twin_link import connect_twin, finished, serve_twin  # noqa: F401 - re-exported
from vision.calibration import Calibration, zyz_to_matrix

if TYPE_CHECKING:  # started on demand: an in-process twin never imports multiprocessing's machinery
    from sim_adapters.render_process import RenderProcess

DEFECT_KINDS = ("missing", "short", "narrow", "wide", "bent", "extra")
LOCATIONS = ("hopper", "surface", "gripper", "pallet", "reject_bin", "purged", "floor")


@dataclass
class TwinPart:
    uid: int
    correct: bool  # hidden truth: teeth bent toward the camera when lying on the feeder
    defects: tuple[ToothDefect, ...]
    location: str = "hopper"
    x_mm: float = 0.0
    y_mm: float = 0.0
    rotation_deg: float = 0.0
    slot: tuple[int, int, int] | None = None  # (pallet number, row, col) when palletized
    layer: int = 0  # on the surface: 0 on the plate, PILED lying on other washers


@dataclass(frozen=True)
class TwinConfig:
    """Physical set-up of the simulated cell and its imperfections."""

    geometry: WasherGeometry
    calibration: Calibration
    feeder_frame: tuple[float, float, float, float, float, float]
    pallet_origin: tuple[float, float, float, float, float, float]
    pallet_rows: int
    pallet_cols: int
    pallet_pitch_x_mm: float
    pallet_pitch_y_mm: float
    reject_bin: tuple[float, float, float]  # centre x, y (robot mm) and radius mm
    inspection_pose: tuple[float, float, float, float, float, float]
    closeup_px_per_mm: float  # the inspection rig's scale: the cell's (cell config), never a default here
    hopper_parts: int = 300
    defect_rate: float = 0.1
    seed: int = 1
    surface_mm: tuple[float, float] = (250.0, 180.0)
    dispense_per_rep: float = 2.5  # mean washers dropped per dispense repetition
    feed_step_mm: float = 12.0  # mean travel per feed repetition
    flip_p: float = 0.5  # chance that one flip repetition turns a washer over
    climb_overlap_frac: float = 0.5  # driven this far (x OD) into a washer stopped by a wall: rides up on it
    pick_tolerance_mm: float = 1.2  # the gripper fingers still enter the hole this far off centre
    pick_height_tolerance_mm: float = 1.5
    place_tolerance_mm: float = 2.5
    miss_rate: float = 0.0  # picks that fail although aligned (slip, bounce)
    drop_rate: float = 0.0  # held parts that fall off during a move
    feeder_lighting: Lighting | None = None
    inspection_tolerance_mm: float = 3.0
    grip_with_open: bool = True  # inner-hole gripper: opening the fingers holds the part
    #: the device simulators' time factor over this twin (1 real time, 0 as fast as they answer): a cell
    #: talking to them over the wire scales its own waits (gripper settle, starved retry) by it
    time_scale: float = 1.0


#: Discs on the plate may overlap this much (mm) after settling: the relaxation stops there.
OVERLAP_TOL_MM = 0.05
#: ``TwinPart.layer`` of a washer lying on others (in a pile); 0 is on the plate.
PILED = 1
_RELAX_SWEEPS = 200
_CLIMB_ROUNDS = 4
_SETTLE_ROUNDS = 6


def _clamp(xy: np.ndarray, radius_mm: float, surface_mm: tuple[float, float]) -> np.ndarray:
    w, h = surface_mm
    return np.clip(xy, [radius_mm, radius_mm], [w - radius_mm, h - radius_mm])


def _reflect(xy: np.ndarray, radius_mm: float, surface_mm: tuple[float, float]) -> np.ndarray:
    """Back inside the walls, a disc pushed through one by as much as it was pushed. Clamping instead would
    line discs pressed into a wall up on one line, where their pushes have no component away from it and a
    row longer than the wall never resolves."""
    w, h = surface_mm
    lo = np.array([radius_mm, radius_mm])
    hi = np.array([w - radius_mm, h - radius_mm])
    xy = np.where(xy < lo, 2 * lo - xy, xy)
    xy = np.where(xy > hi, 2 * hi - xy, xy)
    return np.clip(xy, lo, hi)


def _overlaps(xy: np.ndarray, radius_mm: float, tol_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (i < j) of discs overlapping by more than ``tol_mm``."""
    d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
    return np.nonzero(np.triu(d < 2 * radius_mm - tol_mm, 1))


def _relax(
    xy: np.ndarray, radius_mm: float, surface_mm: tuple[float, float], tol_mm: float, sweeps: int
) -> np.ndarray:
    """Push overlapping discs of one layer apart, all pairs at once per sweep (Jacobi), inside the walls."""
    xy = _clamp(xy, radius_mm, surface_mm)
    n = len(xy)
    if n < 2:
        return xy
    eye = np.eye(n, dtype=bool)
    for _ in range(sweeps):
        diff = xy[:, None, :] - xy[None, :, :]  # (n, n, 2): from j to i
        d = np.hypot(diff[..., 0], diff[..., 1])
        over = (d < 2 * radius_mm - tol_mm) & ~eye
        if not over.any():
            break
        # coincident centres: separate along a fixed direction, i away from j by index order
        tiny = d < 1e-6
        sign = np.where(np.arange(n)[:, None] > np.arange(n)[None, :], 1.0, -1.0)
        ux = np.where(tiny, sign, diff[..., 0] / np.where(tiny, 1.0, d))
        uy = np.where(tiny, 0.0, diff[..., 1] / np.where(tiny, 1.0, d))
        # each disc of a pair moves half the overlap (plus a hair, so touching discs end just apart)
        push = np.where(over, (2 * radius_mm - d) / 2 + tol_mm / 4, 0.0)
        xy = xy + np.stack([(push * ux).sum(1), (push * uy).sum(1)], 1)
        xy = _reflect(xy, radius_mm, surface_mm)
    return xy


def settle_discs(
    xy: np.ndarray,
    layer: np.ndarray,
    radius_mm: float,
    surface_mm: tuple[float, float],
    *,
    tol_mm: float = OVERLAP_TOL_MM,
    sweeps: int = _RELAX_SWEEPS,
) -> tuple[np.ndarray, np.ndarray]:
    """Settle discs of ``radius_mm`` at ``xy`` (n, 2; mm) on ``layer`` (n,: 0 plate, ``PILED``) inside
    ``surface_mm``.

    Returns new (xy, layer): every disc inside the walls; discs on the plate overlap by at most ``tol_mm``;
    a piled disc overlaps some disc on the plate (it lies on it) and is kept apart from the other piled ones
    as far as there is room (a heap may hold several on one). Discs left overlapping on the plate after the
    relaxation (a jam: no room) climb, those pressed hardest first; a piled disc with nothing beneath falls
    onto the plate. Pure function: vectorised over all pairs of a layer, no per-pair Python loop.
    """
    xy = _clamp(np.asarray(xy, np.float64).reshape(-1, 2).copy(), radius_mm, surface_mm)
    layer = np.minimum(np.asarray(layer, np.int64).reshape(-1), PILED).clip(0)
    if len(xy) == 0:
        return xy, layer
    for rnd in range(_SETTLE_ROUNDS):
        idx = np.flatnonzero(layer == 0)
        for climb_rnd in range(_CLIMB_ROUNDS):
            if len(idx) == 0:
                break
            xy[idx] = _relax(xy[idx], radius_mm, surface_mm, tol_mm, sweeps)
            i, j = _overlaps(xy[idx], radius_mm, tol_mm)
            if len(i) == 0:
                break
            # A jam: the discs pressed hardest climb first, the rest get another relaxation with the room
            # they leave; in the last round one disc of every pair still overlapping climbs.
            ov = 2 * radius_mm - np.hypot(*(xy[idx[i]] - xy[idx[j]]).T)
            press = np.bincount(i, ov, len(idx)) + np.bincount(j, ov, len(idx))
            if climb_rnd < _CLIMB_ROUNDS - 1:
                climb = press >= 0.5 * press.max()
            else:
                climb = np.zeros(len(idx), bool)
                climb[j] = True
            layer[idx[climb]] = PILED
            idx = idx[~climb]
        up, plate = np.flatnonzero(layer == PILED), np.flatnonzero(layer == 0)
        if len(up) == 0:
            break
        xy[up] = _relax(xy[up], radius_mm, surface_mm, tol_mm, sweeps // 4)
        if len(plate) == 0:
            layer[up] = 0
            continue
        diff = xy[up, None, :] - xy[None, plate, :]
        d = np.hypot(diff[..., 0], diff[..., 1])
        lying = (d < 2 * radius_mm - tol_mm).any(1)
        if lying.all():
            break
        falls = up[~lying]
        if rnd < _SETTLE_ROUNDS - 1:
            layer[falls] = 0  # onto the plate: settled there in the next round
            continue
        # Out of rounds: the last ones slide onto the nearest washer beneath (half a diameter off its centre).
        k = d[~lying].argmin(1)
        base = xy[plate[k]]
        off = xy[falls] - base
        norm = np.maximum(np.hypot(off[:, 0], off[:, 1]), 1e-9)[:, None]
        xy[falls] = _clamp(base + off / norm * radius_mm, radius_mm, surface_mm)
    return xy, layer


#: the fixture's rest positions: a gripped part lies in it turned by a whole multiple of this
FIXTURE_ROTATION_STEP_DEG = 2.0


def _fixture_rotation_deg(uid: int) -> float:
    """How part ``uid`` lies in the inspection fixture (image angle, deg): random per part, on the fixture's
    rest positions, so that a good part's close-ups repeat and the renderer's memo serves them."""
    steps = round(360.0 / FIXTURE_ROTATION_STEP_DEG)
    return float(np.random.default_rng(uid).integers(0, steps)) * FIXTURE_ROTATION_STEP_DEG


#: images a shared render cache keeps at most (~1 MB each): the scenes every row shares come first
RENDER_CACHE_MAX = 96


class Twin:
    def __init__(self, config: TwinConfig) -> None:
        self.config = config
        self._lock = threading.RLock()
        self._rng = np.random.default_rng(config.seed)
        self._render_rng = np.random.default_rng(config.seed + 7919)
        self._feeder_R = zyz_to_matrix(*config.feeder_frame[3:])  # feeder plane axes in the robot frame
        self._feeder_t = np.asarray(config.feeder_frame[:3], float)
        self.parts: list[TwinPart] = []
        # Indexes of the places parts leave again, so that a long lot (thousands of parts on pallets) costs
        # the same per part as a short one: every location change goes through _move.
        self._at: dict[str, dict[int, TwinPart]] = {loc: {} for loc in ("hopper", "surface", "gripper")}
        self._slots: dict[tuple[int, int, int], int] = {}
        self._next_uid = 1
        self.pallet_number = 1
        self.pallets_done = 0
        self.robot_pose: tuple[float, ...] | None = None
        self.gripping = False
        self._last_release: str | None = None
        self._motions = 0
        self.door_closed = True
        self.estop_ok = True
        self.events: list[
            tuple[str, int | None, str]
        ] = []  # (event, part uid, detail): for tests and debugging
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="twin-closeup")
        self._closeup_jobs: dict[int, Future] = {}
        self.prerender_closeups = True  # off when a benchmark must not share the CPU with the renderer
        #: images rendered before, shared by twins of the same recipe and seed (the fault matrix gives its rows
        #: one dict: each row is a fresh twin over the same washers and, until its fault, the same scenes).
        #: A key holds everything the image depends on, the render noise generator's state included, so a hit
        #: returns the very image a render would (and leaves the generator where the render would have).
        self.render_cache: dict | None = None
        self.sim_cpu = SimCpu()  # what rendering and part physics cost (cell bench lot)
        self._renderer: RenderProcess | None = None  # render_elsewhere(): frames rendered in another process
        self.add_to_hopper(config.hopper_parts)

    # ------------------------------------------------------------------ parts bookkeeping
    def add_to_hopper(self, n: int) -> None:
        """Pour ``n`` new washers into the bulk container (refill after a starved stop)."""
        with self._lock:
            for _ in range(int(n)):
                defects: tuple[ToothDefect, ...] = ()
                if self._rng.random() < self.config.defect_rate:
                    defects = (self._random_defect(),)
                part = TwinPart(self._next_uid, bool(self._rng.random() < 0.5), defects)
                self.parts.append(part)
                self._at["hopper"][part.uid] = part
                self._next_uid += 1

    def _move(self, part: TwinPart, location: str, slot: tuple[int, int, int] | None = None) -> None:
        """Put ``part`` in ``location`` (``slot`` on a pallet), keeping the indexes."""
        self._at.get(part.location, {}).pop(part.uid, None)
        part.location = location
        part.layer = 0
        if location in self._at:
            self._at[location][part.uid] = part
        if location == "pallet" and slot is not None:
            part.slot = slot
            self._slots[slot] = part.uid

    def _random_defect(self) -> ToothDefect:
        g = self.config.geometry
        kind = str(self._rng.choice(DEFECT_KINDS))
        if kind == "extra":
            pos = float(self._rng.choice(g.notch_positions_deg)) if g.notch_positions_deg else 0.0
        else:
            pos = float(self._rng.choice(g.positions_deg()))
        amount = {"missing": 1.0, "short": 0.45, "narrow": 0.4, "wide": 0.4, "bent": 25.0, "extra": 1.0}[kind]
        return ToothDefect(position_deg=pos, kind=kind, amount=amount)

    def pour_on_surface(self, n: int, correct: bool | None = None) -> int:
        """An operator pours ``n`` washers from the hopper straight onto the surface (all right side up, all
        upside down, or random with ``correct=None``); returns how many there were."""
        with self._lock:
            hopper = list(self._at["hopper"].values())[: int(n)]
            w, h = self.config.surface_mm
            r = self.config.geometry.od_mm / 2
            for p in hopper:
                self._move(p, "surface")
                p.x_mm = float(self._rng.uniform(r, w - r))
                p.y_mm = float(self._rng.uniform(r, h - r))
                p.rotation_deg = float(self._rng.uniform(0, 360))
                p.correct = bool(self._rng.random() < 0.5) if correct is None else correct
            self._settle()
            return len(hopper)

    def where(self) -> Counter:
        with self._lock:
            return Counter(p.location for p in self.parts)

    def time_scale(self) -> float:
        """The device simulators' time factor (:attr:`TwinConfig.time_scale`)."""
        return float(self.config.time_scale)

    def conservation(self) -> dict:
        """Counts per location; ``ok`` is False if any part is in an unknown place or counted twice."""
        with self._lock:
            c = Counter(p.location for p in self.parts)
            uids = [p.uid for p in self.parts]
            ok = len(set(uids)) == len(uids) and set(c) <= set(LOCATIONS)
            ok = ok and sum(1 for p in self.parts if p.location == "gripper") <= 1
            return {"ok": ok, "total": len(self.parts), **{k: c.get(k, 0) for k in LOCATIONS}}

    def held_part(self) -> TwinPart | None:
        with self._lock:
            return next(iter(self._at["gripper"].values()), None)

    def surface_parts(self) -> list[TwinPart]:
        with self._lock:
            return [replace(p) for p in self._at["surface"].values()]

    def pallet_contents(self) -> dict[tuple[int, int, int], int]:
        with self._lock:
            return dict(self._slots)

    def last_release(self) -> str | None:
        """Where the last washer the gripper let go of ended up (``pallet``, ``reject_bin``, ``surface``,
        ``floor``), or None if none was released yet: what an operator sees by looking."""
        with self._lock:
            return self._last_release

    def change_washers(
        self, geometry: WasherGeometry, pallet_pitch_mm: tuple[float, float], hopper_parts: int
    ) -> int:
        """A changeover to another washer size, by the operator: the washers left in the hopper and on the
        surface go out (``purged``), the new size is poured into the hopper, and the pallets from now on have
        the new slot pitch. Returns how many washers went out. Refused with a washer in the gripper."""
        with self._lock:
            if self._at["gripper"]:
                raise ValueError("a washer is in the gripper: no changeover")
            out = [*self._at["hopper"].values(), *self._at["surface"].values()]
            for part in out:
                self._move(part, "purged")
            self.config = replace(
                self.config,
                geometry=geometry,
                pallet_pitch_x_mm=float(pallet_pitch_mm[0]),
                pallet_pitch_y_mm=float(pallet_pitch_mm[1]),
            )
            self.add_to_hopper(hopper_parts)
            self.events.append(("washers_changed", None, f"{geometry.od_mm:g} mm, {len(out)} out"))
            return len(out)

    def exchange_pallet(self) -> None:
        """The operator takes the full pallet away and puts an empty one in place."""
        with self._lock:
            self.pallets_done += 1
            self.pallet_number += 1
            self.events.append(("pallet_exchanged", None, str(self.pallet_number)))

    # ------------------------------------------------------------------ feeder
    @metered("physics")
    def feeder_action(self, action: str, reps: int, speed: int) -> None:
        """Apply a completed Anyfeed motion (``adapters.protocols.FeederAction`` value) to the surface."""
        reps = max(1, int(reps))
        with self._lock:
            if action == "dispense":
                self._dispense(reps)
            elif action in ("flip", "flip-forward", "flip-backward"):
                shift = {"flip": 0.0, "flip-forward": 1.0, "flip-backward": -1.0}[action]
                self._flip(reps, shift)
            elif action == "feed-forward":
                self._feed(reps, +1.0)
            elif action == "feed-backward":
                self._feed(reps, -1.0)
            elif action == "purge":
                self._purge(reps)
            else:
                raise ValueError(f"twin: unknown feeder action {action!r}")
            self._settle()
            self.events.append((f"feeder:{action}", None, f"reps={reps} speed={speed}"))

    def _surface(self) -> list[TwinPart]:
        return list(self._at["surface"].values())

    def surface_layers(self) -> Counter:
        """Washers on the surface per layer (0: on the plate, ``PILED``: in piles)."""
        with self._lock:
            return Counter(p.layer for p in self._surface())

    def _shake_down(self) -> list[TwinPart]:
        """A motion starts: the vibration brings every pile down onto the plate (settling stacks it again
        where there is no room)."""
        surf = self._surface()
        for p in surf:
            p.layer = 0
        return surf

    def _dispense(self, reps: int) -> None:
        n = int(self._rng.poisson(self.config.dispense_per_rep * reps))
        hopper = list(itertools.islice(self._at["hopper"].values(), n))
        w, h = self.config.surface_mm
        r = self.config.geometry.od_mm / 2
        for p in hopper:
            self._move(p, "surface")
            # the bulk container drops parts onto the rear of the surface
            p.x_mm = float(self._rng.uniform(r, min(w * 0.35, w - r)))
            p.y_mm = float(self._rng.uniform(r, h - r))
            p.rotation_deg = float(self._rng.uniform(0, 360))
            p.correct = bool(self._rng.random() < 0.5)

    def _flip(self, reps: int, shift: float) -> None:
        p_turn = 1.0 - (1.0 - self.config.flip_p) ** reps  # probability of an odd number of turns, roughly
        surf = self._shake_down()
        for p in surf:
            if self._rng.random() < p_turn:
                p.correct = not p.correct
            p.x_mm += float(self._rng.normal(shift * self.config.feed_step_mm * 0.5 * reps, 6.0))
            p.y_mm += float(self._rng.normal(0.0, 6.0))
            p.rotation_deg = float(self._rng.uniform(0, 360))
        if shift:
            self._drive_into_wall(surf, shift)

    def _feed(self, reps: int, direction: float) -> None:
        surf = self._shake_down()
        for p in surf:
            p.x_mm += direction * float(self._rng.normal(self.config.feed_step_mm * reps, 2.0))
            p.y_mm += float(self._rng.normal(0.0, 2.5))
            p.rotation_deg = (p.rotation_deg + float(self._rng.normal(0, 20))) % 360
        self._drive_into_wall(surf, direction)

    def _drive_into_wall(self, surf: list[TwinPart], direction: float) -> None:
        """Washers conveyed in ``direction`` (+1 towards the front wall, -1 towards the rear) that the wall
        stops cannot give way: one driven deep into such a washer rides up onto it (a pile)."""
        if not surf:
            return
        w, _h = self.config.surface_mm
        r = self.config.geometry.od_mm / 2
        x = np.array([p.x_mm for p in surf])
        y = np.array([p.y_mm for p in surf])
        wall_x = w - r if direction > 0 else r
        stopped = (x >= wall_x) if direction > 0 else (x <= wall_x)
        x = np.clip(x, r, w - r)
        if not stopped.any() or stopped.all():
            for p, xi in zip(surf, x, strict=True):
                p.x_mm = float(xi)
            return
        s_idx, m_idx = np.flatnonzero(stopped), np.flatnonzero(~stopped)
        d = np.hypot(x[m_idx, None] - x[None, s_idx], y[m_idx, None] - y[None, s_idx])
        climbs = (d < 2 * r * (1.0 - self.config.climb_overlap_frac)).any(1)
        for k, p in enumerate(surf):
            p.x_mm = float(x[k])
        for k in m_idx[climbs]:
            surf[k].layer = PILED

    def _purge(self, reps: int) -> None:
        # Purge runs the surface backwards with the gate open: parts near the rear edge leave the surface.
        for p in self._shake_down():
            p.x_mm -= float(self._rng.normal(self.config.feed_step_mm * 2 * reps, 3.0))
            if p.x_mm < 0:
                self._move(p, "purged")

    def _settle(self) -> None:
        """Walls and piles (see :func:`settle_discs`); some washers stay touching, as on a real feeder."""
        surf = self._surface()
        if not surf:
            return
        xy = np.array([[p.x_mm, p.y_mm] for p in surf])
        layer = np.array([p.layer for p in surf])
        xy, layer = settle_discs(xy, layer, self.config.geometry.od_mm / 2, self.config.surface_mm)
        for p, (x, y), lv in zip(surf, xy, layer, strict=True):
            p.x_mm, p.y_mm, p.layer = float(x), float(y), int(lv)

    # ------------------------------------------------------------------ robot
    def robot_to_feeder(self, pose: tuple[float, ...]) -> np.ndarray:
        """Robot-frame point (mm) -> feeder-plane coordinates (mm; z above the surface)."""
        p = np.asarray(pose[:3], float)
        return self._feeder_R.T @ (p - self._feeder_t)

    def motions(self) -> int:
        """Robot motions and gripper actuations applied so far (what a test watches for 'nothing moved')."""
        with self._lock:
            return self._motions

    @metered("physics")
    def robot_at(self, pose: tuple[float, ...]) -> None:
        with self._lock:
            self._motions += 1
            self.robot_pose = tuple(float(v) for v in pose)
            held = self.held_part()
            if held is not None and self.config.drop_rate and self._rng.random() < self.config.drop_rate:
                self._move(held, "floor")
                self.gripping = False
                self.events.append(("dropped", held.uid, "fell off during a move"))

    def drop_held(self, why: str) -> bool:
        """The washer in the gripper falls to the floor now (a fault plan's dropped washer); False if none."""
        with self._lock:
            held = self.held_part()
            if held is None:
                return False
            self._move(held, "floor")
            self.gripping = False
            self.events.append(("dropped", held.uid, why))
            return True

    @metered("physics")
    def robot_gripper(self, open_: bool, pose: tuple[float, ...] | None = None) -> None:
        """The gripper fingers opened (``open_``) or closed at ``pose`` (robot frame, mm); whether that takes
        or lets go of a part depends on the gripper (``grip_with_open``)."""
        grip = open_ == self.config.grip_with_open
        with self._lock:
            self._motions += 1
            if pose is not None:
                self.robot_pose = tuple(float(v) for v in pose)
            if grip == self.gripping:
                return
            self.gripping = grip
            pose = self.robot_pose
            if grip:
                self._grip(pose)
            else:
                self._release(pose)

    def _grip(self, pose) -> None:
        if pose is None:
            return
        u, v, w = self.robot_to_feeder(pose)
        if abs(w - self.config.geometry.thickness_mm / 2) > self.config.pick_height_tolerance_mm:
            self.events.append(("grip_empty", None, f"gripper at z={w:.2f} mm above the surface"))
            return
        surf = self._surface()
        if not surf:
            self.events.append(("grip_empty", None, "no part on the surface"))
            return
        d = np.array([math.hypot(p.x_mm - u, p.y_mm - v) for p in surf])
        # the fingers reach the top washer of a pile first
        layers = np.array([p.layer for p in surf])
        near = d <= self.config.pick_tolerance_mm
        k = int(np.argmin(d)) if not near.any() else int(np.lexsort((d, -layers, ~near))[0])
        if d[k] > self.config.pick_tolerance_mm:
            self.events.append(("grip_empty", None, f"nearest part {d[k]:.2f} mm off centre"))
            return
        if self.config.miss_rate and self._rng.random() < self.config.miss_rate:
            surf[k].x_mm += float(self._rng.normal(0, 1.5))
            surf[k].y_mm += float(self._rng.normal(0, 1.5))
            self.events.append(("grip_missed", surf[k].uid, "slipped"))
            return
        self._move(surf[k], "gripper")
        self._prepare_closeup(surf[k])
        self.events.append(("gripped", surf[k].uid, f"{d[k]:.2f} mm off centre"))

    def _release(self, pose) -> None:
        held = self.held_part()
        if held is None:
            return
        self._place(held, pose)
        self._last_release = held.location

    def _place(self, held: TwinPart, pose) -> None:
        c = self.config
        x, y, z = (pose or (math.nan, math.nan, math.nan))[:3]
        slot = self._slot_at(x, y, z)
        if slot is not None:
            taken = self._slots
            key = (self.pallet_number, *slot)
            if key in taken:
                self._move(held, "floor")
                self.events.append(
                    ("double_placement", held.uid, f"slot {slot} already holds part {taken[key]}")
                )
                return
            self._move(held, "pallet", key)
            self.events.append(("placed", held.uid, f"pallet {self.pallet_number} slot {slot}"))
            return
        bx, by, br = c.reject_bin
        if math.hypot(x - bx, y - by) <= br:
            self._move(held, "reject_bin")
            self.events.append(("rejected", held.uid, "reject bin"))
            return
        u, v, w = self.robot_to_feeder(pose) if pose is not None else (math.nan,) * 3
        sw, sh = c.surface_mm
        if 0 <= u <= sw and 0 <= v <= sh and w < 50:
            self._move(held, "surface")
            held.x_mm, held.y_mm = float(u), float(v)
            self._settle()
            self.events.append(("released_on_feeder", held.uid, f"({u:.1f}, {v:.1f}) mm"))
            return
        self._move(held, "floor")
        self.events.append(("dropped", held.uid, f"released at {pose}"))

    def _slot_at(self, x: float, y: float, z: float) -> tuple[int, int] | None:
        c = self.config
        R = zyz_to_matrix(*c.pallet_origin[3:])
        local = R.T @ (np.array([x, y, z]) - np.asarray(c.pallet_origin[:3]))
        col = round(local[0] / c.pallet_pitch_x_mm)
        row = round(local[1] / c.pallet_pitch_y_mm)
        if not (0 <= row < c.pallet_rows and 0 <= col < c.pallet_cols):
            return None
        off = math.hypot(local[0] - col * c.pallet_pitch_x_mm, local[1] - row * c.pallet_pitch_y_mm)
        if off > c.place_tolerance_mm or abs(local[2]) > 10.0:
            return None
        return (int(row), int(col))

    # ------------------------------------------------------------------ sensors
    def io_inputs(self) -> dict:
        with self._lock:
            return {
                "part_present": self.held_part() is not None,
                "door_closed": self.door_closed,
                "estop_ok": self.estop_ok,
            }

    def render(self, camera: str) -> np.ndarray:
        """Mono8 frame of camera ``"feeder"`` (1024x768) or ``"inspection"`` (1360x1024)."""
        return self.render_job(camera).result()

    def render_job(self, camera: str) -> Future:
        """The frame of ``camera`` (see :meth:`render`) as a ``Future``: already done when the twin renders
        in-process, running when it renders in a process of its own (:meth:`render_elsewhere`), so that a
        simulated camera can wait for it without holding up the cell. The scene is the one at this call."""
        if camera == "feeder":
            if self._renderer is None:
                return finished(self._render_feeder)
            poses, lighting, size_rc = self._feeder_scene()
            c = self.config
            job = self._renderer.feeder(poses, c.geometry, c.calibration.px_per_mm, lighting, size_rc)
            self._closeups_ahead()
            return self._from_worker("render_feeder", job)
        if camera == "inspection":
            return self._inspection_job()
        raise ValueError(f"twin: unknown camera {camera!r}")

    def render_elsewhere(self) -> None:
        """From now on render every frame in a process of its own (``sim_adapters.render_process``): the same
        images, on another core than the cell's. The shared ``render_cache`` is then not used. :meth:`close`
        ends that process."""
        if self._renderer is None:
            from sim_adapters.render_process import RenderProcess

            self._renderer = RenderProcess(self._render_rng.bit_generator.state)

    def close(self) -> None:
        """End the render process, if there is one (an in-process twin holds nothing to release)."""
        renderer, self._renderer = self._renderer, None
        if renderer is not None:
            renderer.close()

    def _from_worker(self, kind: str | None, job: Future) -> Future:
        """The image of a render process job, its CPU metered under ``kind`` (None: not metered)."""
        out: Future = Future()

        def done(f: Future) -> None:
            try:
                img, cpu_s = f.result()
            except BaseException as exc:  # noqa: BLE001 - handed to whoever waits for the frame
                out.set_exception(exc)
                return
            if kind is not None:
                self.sim_cpu.add(kind, cpu_s)
            out.set_result(img)

        job.add_done_callback(done)
        return out

    def _feeder_scene(self) -> tuple[list[WasherPose], Lighting, tuple[int, int]]:
        """What a feeder frame shows now: the washers' poses in the image, the lighting, the size (rows, cols)."""
        c = self.config
        with self._lock:
            surf = [replace(p) for p in self._surface()]
        if surf:
            px = c.calibration.feeder_mm_to_pixel(np.array([[p.x_mm, p.y_mm] for p in surf]))
        else:
            px = np.zeros((0, 2))
        poses = [
            WasherPose(x_px=float(q[0]), y_px=float(q[1]), rotation_deg=p.rotation_deg, correct=p.correct)
            for p, q in zip(surf, px, strict=True)
        ]
        w, h = c.calibration.image_size
        return poses, c.feeder_lighting or Lighting.backlit(), (h, w)

    @metered("render_feeder")
    def _render_feeder(self) -> np.ndarray:
        c = self.config
        poses, lighting, (h, w) = self._feeder_scene()
        cache = self.render_cache
        if cache is not None:
            key = (
                "feeder",
                tuple(poses),
                c.geometry,
                lighting,
                c.calibration.px_per_mm,
                (h, w),
                repr(self._render_rng.bit_generator.state),
            )
            if key in cache:
                img, rng_after = cache[key]
                self._render_rng.bit_generator.state = rng_after
                return img
        img, _truth = render_feeder(
            poses,
            c.geometry,
            px_per_mm=c.calibration.px_per_mm,
            lighting=lighting,
            size_rc=(h, w),
            rng=self._render_rng,
        )
        if cache is not None and len(cache) < RENDER_CACHE_MAX:
            img.flags.writeable = False  # shared between rows: a consumer that writes would fail loudly
            cache[key] = (img, self._render_rng.bit_generator.state)
        return img

    def _inspection_job(self) -> Future:
        c = self.config
        with self._lock:
            held = self.held_part()
            pose = self.robot_pose
            at_rig = pose is not None and (
                math.dist(pose[:3], c.inspection_pose[:3]) <= c.inspection_tolerance_mm
            )
            defects = held.defects if held else ()
            rot = _fixture_rotation_deg(held.uid) if held else 0.0
        if held is None or not at_rig:
            # empty fixture: bright background and sensor noise only
            if self._renderer is not None:
                return self._from_worker(None, self._renderer.empty_fixture())
            return finished(render_empty_fixture, self._render_rng)
        return self._closeup_of(held.uid, defects, rot)

    def _closeup_of(self, uid: int, defects, rot: float) -> Future:
        """The close-up of part ``uid``, prepared in the background since it was gripped (rendering is a cost
        of the simulator, not of the cell: it must not stretch the simulated cycle)."""
        with self._lock:
            job = self._closeup_jobs.pop(uid, None)
        if job is not None:
            return job
        if self._renderer is not None:
            return self._closeup_remote(uid, defects, rot)
        return finished(self._closeup_of_uncached, uid, defects, rot)

    def _prepare_closeup(self, part: TwinPart) -> None:
        if not self.prerender_closeups:
            return
        rot = _fixture_rotation_deg(part.uid)
        uid, defects = part.uid, part.defects
        if self._renderer is not None:
            with self._lock:
                if uid not in self._closeup_jobs:  # prepared ahead when the feeder camera saw it
                    self._closeup_jobs[uid] = self._closeup_remote(uid, defects, rot)
            return
        self._closeup_jobs[uid] = self._pool.submit(lambda: self._closeup_of_uncached(uid, defects, rot))

    def _closeups_ahead(self) -> None:
        """With a render process: a close-up for every washer the feeder camera sees that has none yet (each
        one is picked sooner or later, and its close-up depends on the washer alone), so the close-up is
        ready when the washer reaches the rig; those of washers no longer on the surface or held are
        dropped."""
        if not self.prerender_closeups:
            return
        with self._lock:
            on_surface = {p.uid: p for p in self._surface()}
            held = self.held_part()
            keep = set(on_surface) | ({held.uid} if held is not None else set())
            for uid in [u for u in self._closeup_jobs if u not in keep]:
                del self._closeup_jobs[uid]  # a purged washer's: its render, if still running, is wasted
            # not the held washer's: its close-up was prepared, and may have been taken already
            todo = [p for uid, p in on_surface.items() if uid not in self._closeup_jobs]
            for part in todo:
                self._closeup_jobs[part.uid] = self._closeup_remote(
                    part.uid, part.defects, _fixture_rotation_deg(part.uid)
                )

    def _closeup_remote(self, uid: int, defects, rot: float) -> Future:
        c = self.config
        job = self._renderer.closeup(c.geometry, tuple(defects), c.closeup_px_per_mm, rot, c.seed, uid)
        return self._from_worker("render_closeup", job)

    @metered("render_closeup")
    def _closeup_of_uncached(self, uid: int, defects, rot: float) -> np.ndarray:
        cache = self.render_cache
        key = (
            "closeup",
            self.config.seed,
            self.config.geometry,
            self.config.closeup_px_per_mm,
            uid,
            tuple(defects),
            rot,
        )
        if cache is not None and key in cache:
            return cache[key]
        rng = np.random.default_rng((self.config.seed, uid))
        img, _truth = render_closeup(
            self.config.geometry,
            defects=defects,
            px_per_mm=self.config.closeup_px_per_mm,
            rotation_deg=rot,
            rng=rng,
            memo=not defects,  # a good part's poses repeat (see _fixture_rotation_deg); a defect's hardly
        )
        if cache is not None and len(cache) < RENDER_CACHE_MAX:
            img.flags.writeable = False  # shared between rows: a consumer that writes would fail loudly
            cache[key] = img
        return img
