"""Simulator of the robot side of the AdeptServer protocol (Adept V+ server on a SmartController CX).

It speaks the same bytes as ``adapters/vplus/cellserver.V2`` (superset: error and state replies) or, with
``legacy=True``, as the original AdeptServer ``server`` program, where any robot error kills the V+ task
and the client only sees silence.

Model (no kinematics): the tool pose (x, y, z mm, yaw, pitch, roll deg) and the joints are 6-vectors. A
motion is a linear interpolation of the 6-vector lasting what ``sim_adapters.timing`` says (the model the
in-process robot uses too: ``robot_motion_s`` / ``robot_joint_motion_s``; ``v_mm_s`` and ``v_deg_s``
override its velocities), scaled by ``time_scale`` (1 real time, 0 instant); a change of the gripper
takes ``timing.GRIPPER_S``. As on V+, ``done`` of a motion skill is sent when the motion has
*started*; ``break`` replies when it has finished. A new motion waits for the previous one to finish first.
Cartesian moves leave the joints unchanged and joint moves leave the pose unchanged.

Digital twin (optional ``twin`` object, or ``--twin ADDRESS`` for a twin served by
``sim_adapters.twin.serve_twin``): after each completed motion ``twin.robot_at(pose6)``; when the gripper
changes ``twin.robot_gripper(open_, pose6)`` (``open_`` True = valves driven open). An exception in the twin
is logged and never stops the server.

Fault knobs (methods, or JSON lines on the control port when run as a process):

=========================================  ===============================================================
``{"cmd": "estop", "on": true}``           in-flight and later requests get ``E_ESTOP`` (queries still
                                           answer); drops high power. Legacy: the task dies (silence).
``{"cmd": "power", "on": false}``          motions get ``E_POWER_OFF``; an in-flight motion stops.
                                           Legacy: the next motion kills the task.
``{"cmd": "program", "state": S}``         ``running`` | ``silent`` (accept, never answer) |
                                           ``refused`` (listening socket closed). Changing it drops clients.
``{"cmd": "drop_next", "skill": K}``       the next request ``K`` is executed (``break``: not waited for)
                                           and the connection is closed instead of replying.
``{"cmd": "silence_next", "skill": K}``    the next request ``K`` is executed but never answered.
``{"cmd": "reach", "box": [6 numbers]}``   the workspace box x/y/z min/max mm (cellserver.V2's
                                           ``cs.ws.*``); outside -> ``E_UNREACHABLE``.
``{"cmd": "joint_moves", "on": true}``     allow joint-space motions (``cs.joint.ok``; off by default).
``{"cmd": "monitor_speed", "pct": 30}``    the pendant's monitor speed: motions at speed x pct / 100.
``{"cmd": "status"}``                      pose, joints, gripper, power, estop, program, request counts
                                           (``executed`` per skill; ``received_skills``: every request
                                           line per skill, also the refused ones).
``{"cmd": "shutdown"}``                    stop the process.
=========================================  ===============================================================

Every control line also carries the run's token (``"token"``; :mod:`sim_adapters.control_channel`): the
process prints it in its ready line (``control_token``) and, with ``--control-token-file``, writes it to a
new 0600 file. A line without it is refused and its connection closed. Each control line gets one JSON reply
line (``{"ok": true, ...}`` or ``{"ok": false, "error": ...}``).

Run as a process::

    python -m sim_adapters.vplus_sim --port 1234 [--legacy] [--time-scale 1] [--control-port 0] [--twin ADDRESS]

prints one ready line, e.g. ``{"ready": true, "host": "127.0.0.1", "port": 1234, "control_port": 40111,
"control_token": "...", ...}``.
Everything binds to 127.0.0.1.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import signal
import sys
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

import structlog

from sim_adapters import timing
from sim_adapters.control_channel import (
    TOKEN_FIELD,
    add_token_file_argument,
    new_token,
    remove_token_file,
    start_control_server,
    write_token_file,
)
from sim_adapters.fault_plan import FaultPlanError
from sim_adapters.twin_link import connect_twin
from sim_adapters.vplus_arm import DEFAULT_HOME_POSE, HOME_JOINTS_DEG, ReachBox, Vec6, compose_tool
from sim_adapters.wire_faults import RobotSteps, add_faults_argument, wire_faults_from_args

__all__ = ["VPlusSim", "connect_twin", "main"]

HOST = "127.0.0.1"

# The skill tables, written from the protocol reference (shared/reference/protocols.md, sections 2.3 and
# 2.7) and not imported from the adapter under test, so a wrong table on either side fails a test
# (tests/test_vplus_server.py holds this table, the adapter's and cellserver.V2's to each other).
#: skill -> number of numeric arguments (the superset server, cellserver.V2).
SKILL_ARGS: dict[str, int] = {
    # motions: done = the motion has started; break answers when it has finished
    "move_to": 6,  # x,y,z,yaw,pitch,roll: MOVE TRANS(...)
    "moves_to": 6,  # straight line: MOVES
    "move_rel_tool": 6,  # MOVE HERE:TRANS(...)
    "move_rel_world": 6,  # DECOMPOSE(HERE) + deltas
    "move_joints": 6,  # j1..j6 deg
    "move_rel_joints": 6,  # dj1..dj6
    "appro": 7,  # x,y,z,yaw,pitch,roll,dz: dz mm back along tool Z of the pose
    "depart": 1,  # dz along tool Z from here
    "movehome": 0,  # #PPOINT(0,-90,180,0,90,0)
    "break": 0,  # wait until the motion completes
    "set_speed": 1,  # 1..100
    "gripper_open": 0,
    "gripper_close": 0,
    "enable_air": 0,
    "disable_air": 0,
    "get_pose": 0,
    "get_joints": 0,
    "get_state": 0,
    "reset": 0,  # clear the error latch
    "stop": 0,  # BRAKE: abort the running motion; its break answers E_STOPPED
}
#: The original AdeptServer's skills (protocols.md 2.3; anything else is CALLS-ed and kills its task).
LEGACY_SKILLS = frozenset(
    {"move_to", "move_rel_world", "move_rel_tool", "move_joints", "move_rel_joints", "set_speed", "break"}
    | {"gripper_open", "gripper_close", "enable_air", "disable_air", "movehome"}
)
MOTION_SKILLS = frozenset(
    {"move_to", "moves_to", "move_rel_tool", "move_rel_world", "move_joints", "move_rel_joints"}
    | {"appro", "depart", "movehome"}
)
QUERY_SKILLS = frozenset({"get_state", "get_pose", "get_joints"})
# Site I/O numbers of the gripper, as parameters at the top of cellserver.V2.
SIG_AIR, SIG_GRIP_CLOSE, SIG_GRIP_OPEN = 8, 99, 100

_DROP = object()  # reply sentinel: close the connection instead of replying
_GO_ON = object()  # fault-plan sentinel: nothing replaces the request, execute it


@dataclass
class _Segment:
    kind: str  # "pose" | "joints"
    start: Vec6
    target: Vec6
    t0: float
    duration_s: float
    done: asyncio.Event
    interrupted: str | None = None  # error code when stopped by a fault


class VPlusSim:
    """The V+ server side over real TCP on 127.0.0.1 (``port=0`` picks a free port; read ``.port``)."""

    def __init__(
        self,
        host: str = HOST,
        port: int = 0,
        *,
        legacy: bool = False,
        time_scale: float = 1.0,
        twin: Any = None,
        reach: ReachBox | None = None,
        v_mm_s: float = timing.ROBOT_V_MM_S,
        v_deg_s: float = timing.ROBOT_V_DEG_S,
        speed_pct: int = 50,
        home_pose: Vec6 = DEFAULT_HOME_POSE,
        allowed_clients: tuple[str, ...] = ("127.0.0.1",),
        joint_moves: bool = False,
        faults: Any = None,
    ) -> None:
        if host not in ("127.0.0.1", "localhost"):
            raise ValueError("the simulator binds to 127.0.0.1 only")
        if time_scale < 0:
            raise ValueError(f"time_scale = {time_scale} must be >= 0")
        self.host, self.port = host, port
        self.legacy = legacy
        self.time_scale = time_scale
        self.twin = twin
        self.reach = reach or ReachBox()
        self.v_mm_s, self.v_deg_s = v_mm_s, v_deg_s
        self.speed_pct = speed_pct
        self.monitor_speed_pct = 100  # the pendant's monitor speed: every motion at speed x this / 100
        self.home_pose = home_pose
        self.pose: Vec6 = home_pose
        self.joints: Vec6 = HOME_JOINTS_DEG
        self.signals: dict[int, bool] = {SIG_AIR: False, SIG_GRIP_CLOSE: False, SIG_GRIP_OPEN: False}
        self.gripper_open: bool | None = None
        self.power_on = True
        self.estop = False
        self.program = "running"  # running | silent | refused
        self.err_latch = "0"
        # An error trapped while no request was being executed (an E-stop stopping a motion between its
        # done and the break): answered to the next request, as cellserver.V2's cs.pend.err does.
        self.pending_error: str | None = None
        # cellserver.V2's cs.client: connections from other addresses are closed unanswered
        self.allowed_clients = frozenset(allowed_clients)
        self.refused_clients = 0
        # cellserver.V2's cs.joint.ok: joint-space targets cannot be checked against the workspace box
        self.joint_moves = joint_moves
        self.received: list[str] = []  # every request line received while the program answered
        self.executed: Counter[str] = Counter()  # skills executed (motions started, signals set ...)
        # skills of every request line received, also those refused (E_ESTOP): what a client *sent*
        self.received_skills: Counter[str] = Counter()
        #: this robot's rows of a fault plan (``sim_adapters.wire_faults.WireFaults``), fed at dispatch
        self.faults = faults
        self._steps = RobotSteps()
        self._drop_next: set[str] = set()
        self._silence_next: set[str] = set()
        self._segment: _Segment | None = None
        self._motion_task: asyncio.Task | None = None
        self._server: asyncio.base_events.Server | None = None
        self._clients: set[asyncio.StreamWriter] = set()
        self._t0 = time.monotonic()
        self._log = structlog.get_logger("sim_adapters.vplus_sim").bind(device="vplus_sim", legacy=legacy)

    # -- lifecycle ------------------------------------------------------------------------------------

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._handle, self.host, self.port, reuse_address=True)
        self.port = self._server.sockets[0].getsockname()[1]
        self._log.info("vplus_sim_listening", port=self.port)

    async def stop(self) -> None:
        await self._close_listener()
        self._drop_clients()
        if self._motion_task is not None:
            self._motion_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._motion_task

    async def _close_listener(self) -> None:
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await self._server.wait_closed()
            self._server = None

    def _drop_clients(self) -> None:
        for w in list(self._clients):
            w.close()
        self._clients.clear()

    # -- fault knobs ----------------------------------------------------------------------------------

    def set_estop(self, on: bool) -> None:
        """Press (or release) the E-stop. Pressing drops high power and stops any motion."""
        self.estop = on
        if on:
            self.power_on = False
            if self.legacy:
                self.program = "silent"  # a robot error without REACTE stops the V+ task
            self.err_latch = "E_ESTOP"
            self._interrupt("E_ESTOP")

    def set_power(self, on: bool) -> None:
        if on and self.estop:
            raise ValueError("cannot enable high power while the E-stop is pressed")
        self.power_on = on
        if not on and self._segment is not None:
            if self.legacy:
                self.program = "silent"
            self.err_latch = "E_POWER_OFF"
            self._interrupt("E_POWER_OFF")

    async def set_program(self, state: str) -> None:
        """``running`` | ``silent`` | ``refused``. A change drops every client (the task's LUN is gone)."""
        if state not in ("running", "silent", "refused"):
            raise ValueError(f"program state {state!r} must be running, silent or refused")
        if state != self.program:
            self._drop_clients()
        self.program = state
        if state == "refused":
            await self._close_listener()
        elif self._server is None:
            await self.start()

    def drop_next(self, skill: str) -> None:
        self._drop_next.add(skill)

    def silence_next(self, skill: str) -> None:
        self._silence_next.add(skill)

    def set_reach(self, box: ReachBox) -> None:
        self.reach = box

    def count(self, skill: str) -> int:
        """How many ``skill`` requests were executed."""
        return self.executed[skill]

    def status(self) -> dict:
        return {
            "pose": list(self.current_pose()),
            "joints": list(self.joints),
            "moving": self._segment is not None,
            "gripper_open": self.gripper_open,
            "power_on": self.power_on,
            "estop": self.estop,
            "program": self.program,
            "speed_pct": self.speed_pct,
            "err": self.err_latch,
            "pending_error": self.pending_error,
            "executed": dict(self.executed),
            "received": len(self.received),
            "received_skills": dict(self.received_skills),
            **({"fault_plan": self.faults.status()} if self.faults is not None else {}),
        }

    # -- motion model ---------------------------------------------------------------------------------

    def _now(self) -> float:
        return time.monotonic()

    def _interp(self, seg: _Segment, t: float) -> Vec6:
        frac = 1.0 if seg.duration_s <= 0 else min(1.0, max(0.0, (t - seg.t0) / seg.duration_s))
        return tuple(a + (b - a) * frac for a, b in zip(seg.start, seg.target, strict=True))  # type: ignore[return-value]

    def current_pose(self) -> Vec6:
        seg = self._segment
        if seg is not None and seg.kind == "pose":
            return self._interp(seg, self._now())
        return self.pose

    def current_joints(self) -> Vec6:
        seg = self._segment
        if seg is not None and seg.kind == "joints":
            return self._interp(seg, self._now())
        return self.joints

    def _duration_s(self, start: Vec6, target: Vec6) -> float:
        if self.time_scale == 0:
            return 0.0
        model_s = timing.robot_motion_s(
            start, target, self._effective_speed(), v_mm_s=self.v_mm_s, v_deg_s=self.v_deg_s
        )
        return model_s * self.time_scale

    async def _wait_motion(self) -> _Segment | None:
        seg = self._segment
        if seg is not None:
            await seg.done.wait()
        return seg

    async def _start_motion(self, kind: str, target: Vec6) -> None:
        await self._wait_motion()  # V+: the next MOVE waits for the previous motion
        start = self.pose if kind == "pose" else self.joints
        duration = (
            self._duration_s(start, target) if kind == "pose" else self._joint_duration_s(start, target)
        )
        seg = _Segment(kind, start, target, self._now(), duration, asyncio.Event())
        self._segment = seg
        if duration <= 0:
            self._finish(seg)
        else:
            self._motion_task = asyncio.get_running_loop().create_task(self._run(seg))

    def _joint_duration_s(self, start: Vec6, target: Vec6) -> float:
        if self.time_scale == 0:
            return 0.0
        return (
            timing.robot_joint_motion_s(start, target, self._effective_speed(), v_deg_s=self.v_deg_s)
            * self.time_scale
        )

    def _effective_speed(self) -> float:
        return self.speed_pct * self.monitor_speed_pct / 100.0

    async def _run(self, seg: _Segment) -> None:
        await asyncio.sleep(seg.duration_s)
        if self._segment is seg:
            self._finish(seg)

    def _finish(self, seg: _Segment) -> None:
        if seg.kind == "pose":
            self.pose = seg.target
        else:
            self.joints = seg.target
        self._segment = None
        seg.done.set()
        self._twin_call("robot_at", self.pose)

    def _interrupt(self, code: str, *, latch: bool = True) -> None:
        seg = self._segment
        if seg is None:
            return
        stopped = self._interp(seg, self._now())
        if seg.kind == "pose":
            self.pose = stopped
        else:
            self.joints = stopped
        seg.interrupted = code
        if latch:
            self.pending_error = code  # a break in flight answers it (and clears it); else the next request
        self._segment = None
        if self._motion_task is not None:
            self._motion_task.cancel()
        seg.done.set()
        self._log.warning("vplus_sim_motion_interrupted", code=code, pose=stopped)

    def _twin_call(self, method: str, *args: Any) -> None:
        if self.twin is None:
            return
        try:
            getattr(self.twin, method)(*args)
        except Exception as exc:  # the twin must never take the robot server down
            self._log.error("vplus_sim_twin_failed", method=method, error=repr(exc))

    # -- protocol -------------------------------------------------------------------------------------

    def _ts(self) -> float:
        return time.monotonic() - self._t0

    @staticmethod
    def _f(v: float) -> str:
        text = f"{v:.3f}"
        return "0.000" if text == "-0.000" else text

    def _done(self, req_id: str, t_recv: float, values: Vec6 | None = None) -> str:
        vals = self.current_pose() if values is None else values
        return f"{req_id}:done:{self._f(t_recv)},{self._f(self._ts())}:" + ",".join(self._f(v) for v in vals)

    def _fail(self, req_id: str, code: str, text: str) -> str | None:
        """An error reply (superset); in legacy mode the V+ task dies instead and nothing is sent."""
        if self.legacy:
            self.program = "silent"
            self._log.warning("vplus_sim_task_died", code=code, text=text)
            return None
        if code not in ("E_UNKNOWN_CMD", "E_BAD_ARGS", "E_BUSY", "E_STOPPED"):
            self.err_latch = code
        return f"{req_id}:error:{code}:{text.replace(':', ' ')}"

    def _state_line(self, req_id: str) -> str:
        return (
            f"{req_id}:state:power={int(self.power_on)},estop={int(self.estop)},"
            f"moving={int(self._segment is not None)},prog=1,speed={self.speed_pct},err={self.err_latch},"
            f"mspeed={self.monitor_speed_pct}"
        )

    async def _execute(self, line: str, t_recv: float) -> str | object | None:
        """Run one request line; returns the reply line, None for silence, or ``_DROP``."""
        parts = line.split(":")
        req_id = parts[0]
        skill = parts[1] if len(parts) > 1 else ""
        if len(parts) > 3 or not req_id or not skill:
            return self._fail(req_id or "0", "E_BAD_ARGS", f"malformed request {line[:40]}")
        allowed = LEGACY_SKILLS if self.legacy else SKILL_ARGS
        if skill not in allowed:
            return self._fail(req_id, "E_UNKNOWN_CMD", f"unknown skill {skill}")
        try:
            args = tuple(float(a) for a in parts[2].split(",")) if len(parts) == 3 and parts[2] else ()
        except ValueError:
            return self._fail(req_id, "E_BAD_ARGS", f"{skill} arguments are not numbers")
        if len(args) != SKILL_ARGS[skill] or not all(math.isfinite(a) for a in args):
            return self._fail(
                req_id, "E_BAD_ARGS", f"{skill} takes {SKILL_ARGS[skill]} numbers got {len(args)}"
            )

        if self.faults is not None:
            replaced = await self._fault_plan(req_id, skill)
            if replaced is not _GO_ON:
                return replaced
        if skill in self._drop_next:
            self._drop_next.discard(skill)
            self.executed[skill] += 1
            if skill != "break":
                await self._run_skill(req_id, skill, args, t_recv)
            return _DROP
        silent = skill in self._silence_next
        self._silence_next.discard(skill)
        reply = await self._run_skill(req_id, skill, args, t_recv)
        return None if silent else reply

    async def _fault_plan(self, req_id: str, skill: str) -> str | object | None:
        """Feed the plan's trigger engine with this request and apply what fires through the knobs above;
        ``_GO_ON`` to execute the request as usual, else the reply that replaces it (None: silence)."""
        if self.faults.empty:  # the plan has no robot rows: no twin query per motion
            return _GO_ON
        if skill in MOTION_SKILLS:
            command = "move"
            holding = bool(self._twin_query("io_inputs", {}).get("part_present", False))
            steps: tuple[str, ...] = (self._steps.motion(holding, skill),)
        else:
            command = {"get_state": "state", "set_speed": "set_speed"}.get(skill, "")
            command = "gripper" if skill.startswith("gripper_") else command
            steps = ()
        if not command:
            return _GO_ON
        hits = self.faults.command(command, steps)
        for f in hits.once:
            self._log.warning("vplus_sim_fault_plan", kind=f.kind, skill=skill, step=steps)
            if f.kind == "timeout":
                self.silence_next(skill)
            elif f.kind == "disconnect":
                self.drop_next(skill)
            elif f.kind == "garbage":
                return f"{req_id}~\x7f?{skill}"  # not a reply line of the protocol
            elif f.kind == "unreachable":
                return self._fail(req_id, "E_UNREACHABLE", "target not reachable (fault plan)")
            elif f.kind == "dropped_washer":
                self._twin_call("drop_held", "fell off the gripper (fault plan)")
        for f in hits.begun:
            key = self.faults.started(f)
            self._log.warning("vplus_sim_fault_plan", kind=f.kind, skill=skill, duration_s=f.duration_s)
            if f.kind == "power_off":
                self.set_power(False)
            elif f.kind == "killed":  # nothing listens (frozen: the task accepts and answers nothing, below)
                await self.set_program("refused")
            asyncio.get_running_loop().call_later(
                f.duration_s, lambda key=key: asyncio.ensure_future(self._fault_ended(key))
            )
        if any(f.kind == "power_off" for f in hits.begun):
            return self._fail(req_id, "E_POWER_OFF", "high power is off (fault plan)")
        if any(f.kind == "killed" for f in hits.begun) or any(f.kind == "frozen" for f in hits.active):
            return None  # no answer (a frozen task keeps its clients connected: they time out)
        return _GO_ON

    async def _fault_ended(self, key: int) -> None:
        f = self.faults.ended(key)
        if f is None:
            return
        if f.kind == "power_off" and not self.estop:
            self.set_power(True)
        elif f.kind == "killed":
            await self.set_program("running")

    def _twin_query(self, method: str, default: Any) -> Any:
        if self.twin is None:
            return default
        try:
            return getattr(self.twin, method)()
        except Exception as exc:  # the twin must never take the robot server down
            self._log.error("vplus_sim_twin_failed", method=method, error=repr(exc))
            return default

    async def _run_skill(self, req_id: str, skill: str, args: tuple[float, ...], t_recv: float) -> str | None:
        if self.pending_error and skill not in ("get_state", "reset") and not self.legacy:
            code, self.pending_error = self.pending_error, None
            return self._fail(req_id, code, f"trapped while idle {code}; not executed")
        if skill in QUERY_SKILLS:
            self.executed[skill] += 1
            if skill == "get_state":
                return self._state_line(req_id)
            if skill == "get_joints":
                return self._done(req_id, t_recv, self.current_joints())
            return self._done(req_id, t_recv)
        if self.estop:  # reported only while it holds (cellserver.V2 gates on SWITCH(POWER), STATE(1))
            return self._fail(req_id, "E_ESTOP", "emergency stop is active")
        self.executed[skill] += 1
        if skill == "stop":
            self._interrupt("E_STOPPED", latch=False)
            return self._done(req_id, t_recv)
        if skill == "reset":
            self.err_latch = "0"
            self.pending_error = None
            return self._done(req_id, t_recv)
        if skill == "break":
            seg = await self._wait_motion()
            if seg is not None and seg.interrupted:
                self.pending_error = None
                return self._fail(req_id, seg.interrupted, f"motion stopped by {seg.interrupted}")
            return self._done(req_id, t_recv)
        if skill == "set_speed":
            if not 0 < args[0] <= 100:
                return self._fail(req_id, "E_BAD_ARGS", f"speed {args[0]:g} outside 1..100")
            self.speed_pct = int(round(args[0]))
            return self._done(req_id, t_recv)
        if skill in ("gripper_open", "gripper_close", "enable_air", "disable_air"):
            if self._signals(skill) and self.time_scale > 0:
                await asyncio.sleep(timing.GRIPPER_S * self.time_scale)  # the fingers take time to move
            return self._done(req_id, t_recv)
        if skill in MOTION_SKILLS:
            if not self.power_on:
                return self._fail(req_id, "E_POWER_OFF", "high power is off")
            if self._segment is not None and not self.legacy:  # cellserver.V2: one motion at a time
                return self._fail(req_id, "E_BUSY", "a motion is running")
            return await self._motion(req_id, skill, args, t_recv)
        raise AssertionError(f"unhandled skill {skill}")  # pragma: no cover - tables above are complete

    def _signals(self, skill: str) -> bool:
        """Set the gripper's signals; True when the fingers change."""
        if skill == "disable_air":
            self.signals[SIG_AIR] = False
            return False
        self.signals[SIG_AIR] = True
        if skill == "enable_air":
            return False
        open_ = skill == "gripper_open"
        self.signals[SIG_GRIP_CLOSE], self.signals[SIG_GRIP_OPEN] = not open_, open_
        if self.gripper_open is not open_:
            self.gripper_open = open_
            self._twin_call("robot_gripper", open_, self.current_pose())
            return True
        return False

    async def _motion(self, req_id: str, skill: str, args: tuple[float, ...], t_recv: float) -> str | None:
        if skill in ("move_joints", "move_rel_joints", "movehome"):
            if not self.joint_moves:
                return self._fail(req_id, "E_UNREACHABLE", "joint moves are off (cs.joint.ok)")
            await self._wait_motion()
            if skill == "movehome":
                target = HOME_JOINTS_DEG
            elif skill == "move_joints":
                target = args  # type: ignore[assignment]
            else:
                target = tuple(a + d for a, d in zip(self.joints, args, strict=True))  # type: ignore[assignment]
            if skill == "movehome":
                # Joints only have no forward kinematics here; the home precision point maps to home_pose.
                await self._start_motion("pose", self.home_pose)
            await self._start_motion("joints", target)
            return self._done(req_id, t_recv)
        await self._wait_motion()  # relative targets are computed from where the previous motion ended
        here = self.pose
        if skill in ("move_to", "moves_to"):
            target = args  # type: ignore[assignment]
        elif skill == "move_rel_world":
            target = tuple(a + d for a, d in zip(here, args, strict=True))  # type: ignore[assignment]
        elif skill == "move_rel_tool":
            target = compose_tool(here, args)  # type: ignore[arg-type]
        elif skill == "appro":
            target = compose_tool(args[:6], (0.0, 0.0, -args[6], 0.0, 0.0, 0.0))  # type: ignore[arg-type]
        else:  # depart
            target = compose_tool(here, (0.0, 0.0, -args[0], 0.0, 0.0, 0.0))
        if not self.reach.contains(target):  # cellserver.V2: the workspace box (cs.ws.*), then INRANGE
            return self._fail(
                req_id,
                "E_UNREACHABLE",
                "outside the cell workspace box " + ",".join(self._f(v) for v in target[:3]),
            )
        await self._start_motion("pose", target)
        return self._done(req_id, t_recv)

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = (writer.get_extra_info("peername") or ("?",))[0]
        if peer not in self.allowed_clients:  # cellserver.V2: a client not at cs.client is closed at once
            self.refused_clients += 1
            self._log.warning("vplus_sim_client_refused", peer=peer)
            writer.close()
            return
        self._clients.add(writer)
        buf = b""
        try:
            while True:
                data = await reader.read(2048)
                if not data:
                    break
                t_recv = self._ts()
                buf += data
                # Several commands may arrive in one chunk; a partial line waits for the next chunk.
                while b"\n" in buf:
                    raw, buf = buf.split(b"\n", 1)
                    line = raw.rstrip(b"\r").decode("ascii", "replace")
                    if not line or self.program != "running":
                        continue
                    self.received.append(line)
                    self.received_skills[line.split(":", 2)[1] if line.count(":") else ""] += 1
                    reply = await self._execute(line, t_recv)
                    if reply is _DROP:
                        self._log.info("vplus_sim_dropping_connection", line=line)
                        return
                    if reply is None or writer.is_closing():
                        continue
                    writer.write(reply.encode("ascii") + b"\r\n")  # type: ignore[union-attr]
                    await writer.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            self._clients.discard(writer)
            writer.close()

    # -- control channel ------------------------------------------------------------------------------

    async def control(self, command: dict) -> dict:
        """Apply one control command (the JSON objects in the module docstring)."""
        cmd = command.get("cmd")
        if cmd == "estop":
            self.set_estop(bool(command.get("on", True)))
        elif cmd == "power":
            self.set_power(bool(command.get("on", True)))
        elif cmd == "program":
            await self.set_program(str(command.get("state")))
        elif cmd == "drop_next":
            self.drop_next(str(command["skill"]))
        elif cmd == "silence_next":
            self.silence_next(str(command["skill"]))
        elif cmd == "monitor_speed":
            pct = int(command["pct"])
            if not 1 <= pct <= 100:
                raise ValueError(f"monitor speed {pct} must be 1..100")
            self.monitor_speed_pct = pct
        elif cmd == "joint_moves":
            self.joint_moves = bool(command.get("on", True))
        elif cmd == "reach":
            box = [float(v) for v in command["box"]]
            if len(box) != 6:
                raise ValueError("reach box needs 6 numbers x_min,x_max,y_min,y_max,z_min,z_max")
            self.set_reach(ReachBox(*box))
        elif cmd != "status":
            raise ValueError(f"unknown control command {cmd!r}")
        return {"ok": True, **self.status()}


def _control_handler(sim: VPlusSim, stop: asyncio.Event):
    async def handle(command: dict) -> dict:
        if command.get("cmd") == "shutdown":
            stop.set()
            return {"ok": True}
        return await sim.control(command)

    return handle


async def _serve(args: argparse.Namespace) -> None:
    twin = connect_twin(args.twin) if args.twin else None
    reach = ReachBox(*args.workspace) if args.workspace else None
    sim = VPlusSim(
        port=args.port,
        legacy=args.legacy,
        time_scale=args.time_scale,
        twin=twin,
        reach=reach,
        faults=wire_faults_from_args(args.faults, "robot", twin),
    )
    await sim.start()
    stop = asyncio.Event()
    token = new_token()
    control = await start_control_server(
        _control_handler(sim, stop), token, args.control_port, name="vplus-sim"
    )
    token_file = write_token_file(args.control_token_file, token) if args.control_token_file else None
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    ready = {
        "ready": True,
        "host": HOST,
        "port": sim.port,
        "control_port": control.sockets[0].getsockname()[1],
        TOKEN_FIELD: token,
        "legacy": sim.legacy,
        "time_scale": sim.time_scale,
    }
    print(json.dumps(ready), flush=True)
    try:
        await stop.wait()
    finally:
        remove_token_file(token_file, token)
        control.close()
        await sim.stop()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sim_adapters.vplus_sim", description="Adept V+ AdeptServer simulator on 127.0.0.1."
    )
    parser.add_argument(
        "--port", type=int, default=1234, help="robot protocol port (0 = pick a free one; default 1234)"
    )
    parser.add_argument("--control-port", type=int, default=0, help="JSON control port (default: a free one)")
    add_token_file_argument(parser)
    parser.add_argument(
        "--workspace",
        type=lambda t: [float(v) for v in t.split(",")],
        metavar="XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX",
        help="the cell's workspace box in mm (cellserver.V2's cs.ws.*; default a generous Viper s850 box)",
    )
    parser.add_argument(
        "--legacy", action="store_true", help="behave like the original AdeptServer (no error replies)"
    )
    parser.add_argument(
        "--time-scale", type=float, default=1.0, help="motion time factor: 1 real time, 0 instant"
    )
    parser.add_argument(
        "--twin",
        metavar="ADDRESS",
        help="Unix socket of a digital twin served by sim_adapters.twin.serve_twin (robot_at / robot_gripper calls)",
    )
    add_faults_argument(parser)
    args = parser.parse_args(argv)
    if args.time_scale < 0:
        parser.error(f"--time-scale {args.time_scale} must be >= 0")
    if args.workspace is not None and (
        len(args.workspace) != 6 or not all(map(math.isfinite, args.workspace))
    ):
        parser.error("--workspace needs 6 finite numbers XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX")
    # stdout carries the ready line (read by whoever started the process); logs go to stderr.
    structlog.configure(logger_factory=structlog.PrintLoggerFactory(sys.stderr))
    try:
        asyncio.run(_serve(args))
    except FaultPlanError as exc:
        print(f"vplus_sim: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
