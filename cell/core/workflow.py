"""The workflow core: which device action comes next, decided from the last result. No I/O, no asyncio.

The core holds everything the cell must know between two device calls: the lot and its counts, the washer in
flight (which part, which step, which intent), the pallet map and the reject bin, the retry budgets and the
step choice. The runner asks :meth:`Workflow.next_action`, performs the action through the devices and reports
the outcome with the matching result method (:meth:`seen`, :meth:`fed`, :meth:`picked`, :meth:`inspected`,
:meth:`released`); a device fault is reported with :meth:`failed`.

Actions that move a washer (:class:`Pick`, :class:`Place`, :class:`Reject`) carry the intent the runner must
commit to the store *before* it sends the motion (write-ahead), and confirm after. After a fault or a restart
:meth:`reconcile` decides from the part-present sensor where the washer in flight is; what the sensor cannot
tell (a placement intended but not confirmed, the gripper empty) becomes a :class:`Question` for the operator,
and the pallet (or bin) concerned receives nothing until :meth:`answer` settles it.

The step sequence (Execute's substates)::

    identify -> pick -> inspect -> palletize -> identify ...
        \\-> flip / feed (dispense, feed forward/backward, purge) -> identify

The table of transitions is :data:`STEP_TABLE`: step, the action it performs, and where each outcome leads.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from cell.core.strategy import Action, Decision, FeederCounts, FeederStrategy

STEPS = ("feed", "flip", "identify", "pick", "inspect", "palletize")

#: step -> (action performed, outcome -> next step). Printed by ``cell packml table --workflow``; the tests
#: hold :class:`Workflow` to it.
STEP_TABLE: tuple[tuple[str, str, tuple[tuple[str, str], ...]], ...] = (
    (
        "identify",
        "Look",
        (
            ("pick decided", "pick"),
            ("feeder motion decided", "feed/flip"),
            ("no washers after the dispense budget", "Suspended (HOPPER_EMPTY)"),
            ("flip budget spent", "Held (FLIP_BUDGET)"),
        ),
    ),
    ("feed", "Feed", (("done", "identify"),)),
    ("flip", "Feed", (("done", "identify"),)),
    (
        "pick",
        "Pick",
        (("part present", "inspect"), ("no part", "identify"), ("pick budget spent", "Held (PICK_BUDGET)")),
    ),
    ("inspect", "Inspect", (("verdict", "palletize"), ("part not in the gripper", "fault PART_MISSING"))),
    (
        "palletize",
        "Place | Reject",
        (
            ("not in the gripper before release", "fault PART_MISSING"),
            ("released", "identify | Complete"),
            ("still held", "fault PART_STUCK"),
            ("pallet full / unconfirmed", "Suspended (PALLET_FULL)"),
            ("bin full", "Suspended (REJECT_BIN_FULL)"),
        ),
    ),
)


# ------------------------------------------------------------------------------------------------ settings


@dataclass(frozen=True)
class WorkflowSettings:
    lot_id: str
    target_parts: int
    pallet_rows: int
    pallet_cols: int
    reject_capacity: int
    max_flips_without_pick: int
    max_failed_picks: int
    max_empty_dispenses: int


# ------------------------------------------------------------------------------------------ physical memory

Slot = tuple[int, int]


@dataclass
class PalletMap:
    """The pallet in place: which slot holds which part. ``uncertain`` slots had a placement intended but not
    confirmed; the pallet receives nothing until the operator says whether they are occupied."""

    pallet_id: int
    rows: int
    cols: int
    occupied: dict[Slot, str] = field(default_factory=dict)
    uncertain: dict[Slot, str] = field(default_factory=dict)

    def next_free(self) -> Slot | None:
        if self.uncertain:
            return None
        for r in range(self.rows):
            for c in range(self.cols):
                if (r, c) not in self.occupied:
                    return (r, c)
        return None

    @property
    def full(self) -> bool:
        return len(self.occupied) >= self.rows * self.cols


@dataclass
class RejectBin:
    count: int
    capacity: int
    uncertain: str | None = None  # a part whose drop into the bin was intended but not confirmed

    @property
    def full(self) -> bool:
        return self.count >= self.capacity


@dataclass
class InFlight:
    """The washer the cell is responsible for: reserved at the pick intent, held after a confirmed pick."""

    part_id: str
    target: Any  # cell.vision_stack.Target (opaque here)
    held: bool = False  # False while only the pick is intended
    inspected: bool = False
    verdict: str | None = None
    defects: tuple[str, ...] = ()
    intent: Intent | None = None
    destination: str | None = None


@dataclass(frozen=True)
class Intent:
    """A motion that changes where a washer is, committed before the motion is sent."""

    kind: str  # "pick" | "place" | "reject"
    part_id: str
    pallet_id: int | None = None
    slot: Slot | None = None

    @property
    def text(self) -> str:
        if self.kind == "place":
            return f"place {self.part_id} on pallet {self.pallet_id} slot {self.slot[0]},{self.slot[1]}"
        if self.kind == "reject":
            return f"drop {self.part_id} into the reject bin"
        return f"pick {self.part_id}"


@dataclass
class Counts:
    """What the lot has produced (parts that reached the pallet or the bin, or were lost)."""

    parts_done: int = 0
    good: int = 0
    reject: int = 0
    lost: int = 0
    picks_failed: int = 0
    feeder_actions: dict[str, int] = field(default_factory=dict)
    # runner-side accounting, kept here so one object carries a lot's numbers
    vision_s: float = 0.0
    device_s: float = 0.0
    lookahead_used: int = 0
    background_feeder_actions: int = 0
    # host seconds the robot stood waiting for the feeder: a feeder motion on the main path, or a look-ahead
    # (feeder motion and image) not finished when the robot came back for the next washer
    feeder_wait_s: float = 0.0


@dataclass
class CellMemory:
    """The physical state the cell keeps across lots and restarts (persisted by the store)."""

    pallet: PalletMap
    reject_bin: RejectBin
    in_flight: InFlight | None = None
    part_seq: int = 0  # highest part number of the lot given out so far (parts and pick intents)


# ------------------------------------------------------------------------------------------------- actions


@dataclass(frozen=True)
class Look:
    """Image the feeder (``fresh``: not the look-ahead's image)."""

    fresh: bool = False


@dataclass(frozen=True)
class Feed:
    decision: Decision


@dataclass(frozen=True)
class Pick:
    part_id: str
    target: Any
    intent: Intent


@dataclass(frozen=True)
class Inspect:
    part_id: str


@dataclass(frozen=True)
class Place:
    part_id: str
    pallet_id: int
    slot: Slot
    intent: Intent


@dataclass(frozen=True)
class Reject:
    part_id: str
    intent: Intent


@dataclass(frozen=True)
class Suspend:
    reason: str  # "starved" | "blocked"
    code: str
    message: str


@dataclass(frozen=True)
class Hold:
    code: str
    message: str


@dataclass(frozen=True)
class Fault:
    device: str
    code: str
    message: str


@dataclass(frozen=True)
class Complete:
    """The lot has its parts and no washer is in flight."""


DeviceAction = Look | Feed | Pick | Inspect | Place | Reject
MachineAction = Suspend | Hold | Fault | Complete


# ----------------------------------------------------------------------------------------------- questions


@dataclass(frozen=True)
class Question:
    """Something only the operator can tell: is this slot (or the bin) holding the part?"""

    part_id: str
    where: str  # "slot" | "bin"
    pallet_id: int | None = None
    slot: Slot | None = None

    @property
    def text(self) -> str:
        if self.where == "slot":
            return (
                f"part {self.part_id} was being placed on pallet {self.pallet_id} slot "
                f"{self.slot[0]},{self.slot[1]} and is not in the gripper: is that slot occupied?"
            )
        return f"part {self.part_id} was being dropped into the reject bin and is not in the gripper: is it there?"


@dataclass(frozen=True)
class Finding:
    """What :meth:`Workflow.reconcile` concluded about one washer (the runner traces it)."""

    kind: str  # "continues" | "pick_confirmed" | "pick_missed" | "lost" | "found" | "ask"
    part_id: str | None
    message: str
    question: Question | None = None


# ------------------------------------------------------------------------------------------------ the core


class Workflow:
    def __init__(
        self,
        settings: WorkflowSettings,
        strategy: FeederStrategy,
        memory: CellMemory,
        counts: Counts | None = None,
    ) -> None:
        self.settings = settings
        self.strategy = strategy
        self.memory = memory
        self.counts = counts or Counts()
        self.step = "identify"
        self.decision: Decision | None = None
        self.last_decision: Decision | None = None  # the table's last answer (for the log)
        self.target: Any = None
        self.flips_since_pick = 0
        self.flips_since_dispense = 0
        self.moves_since_pick = 0
        self.failed_picks = 0
        self.empty_dispenses = 0
        self.last_feeder_action: Action | None = None
        self.stopping = False  # Stop: finish the washer in hand, never suspend for it
        # questions a previous run left open (restored memory) are asked again
        self.questions: list[Question] = [
            Question(pid, "slot", memory.pallet.pallet_id, slot)
            for slot, pid in memory.pallet.uncertain.items()
        ]
        if memory.reject_bin.uncertain:
            self.questions.append(Question(memory.reject_bin.uncertain, "bin"))
        if memory.in_flight is not None and memory.in_flight.held:
            self.step = "palletize" if memory.in_flight.inspected else "inspect"

    # --- views ---------------------------------------------------------------------------------------------

    @property
    def in_flight(self) -> InFlight | None:
        return self.memory.in_flight

    @property
    def lot_done(self) -> bool:
        return self.counts.parts_done >= self.settings.target_parts

    def feeder_counts(self, image_counts: FeederCounts) -> FeederCounts:
        """The image's counts plus the core's context counters (what the decision table reads)."""
        return dataclasses.replace(
            image_counts,
            flips_since_pick=self.flips_since_pick,
            flips_since_dispense=self.flips_since_dispense,
            empty_dispenses=self.empty_dispenses,
        )

    # --- the step choice -----------------------------------------------------------------------------------

    def next_action(self) -> DeviceAction | MachineAction:
        """The next thing to do in Execute."""
        part = self.in_flight
        if part is not None and part.held and self.step in ("feed", "flip", "identify", "pick"):
            self.step = "palletize" if part.inspected else "inspect"  # the washer in hand comes first
        if self.lot_done and part is None:
            return Complete()
        if self.step in ("feed", "flip"):
            if self.decision is None or self.decision.action is Action.PICK:
                self.step = "identify"  # nothing decided yet (start of Execute): look first
                return Look()
            return Feed(self.decision)
        if self.step == "identify":
            return Look()
        if self.step == "pick":
            if self.target is None:
                self.step = "identify"  # resumed after a hold: look again before picking
                return Look()
            pid = self._reserve_part_id()
            intent = Intent("pick", pid)
            self.memory.in_flight = InFlight(pid, self.target, intent=intent)
            return Pick(pid, self.target, intent)
        assert part is not None, f"step {self.step} without a washer in flight"
        if self.step == "inspect":
            return Inspect(part.part_id)
        return self._palletize(part)

    def _palletize(self, part: InFlight) -> Place | Reject | Suspend:
        pallet, bin_ = self.memory.pallet, self.memory.reject_bin
        if part.verdict == "good":
            slot = pallet.next_free()
            if slot is not None:
                intent = Intent("place", part.part_id, pallet.pallet_id, slot)
                part.intent = intent
                return Place(part.part_id, pallet.pallet_id, slot, intent)
            if not self.stopping:
                if pallet.uncertain:
                    (r, c), pid = next(iter(pallet.uncertain.items()))
                    return Suspend(
                        "blocked",
                        "PLACE_UNCONFIRMED",
                        f"pallet {pallet.pallet_id} slot {r},{c} (part {pid}) unconfirmed: is it occupied?",
                    )
                return Suspend(
                    "blocked",
                    "PALLET_FULL",
                    f"pallet {pallet.pallet_id} is full",
                )
            # stopping with no free slot: the washer goes to the bin rather than stay in the gripper
            part.verdict, part.defects = "reject", (*part.defects, "pallet_full_at_stop")
        if (bin_.full or bin_.uncertain) and not self.stopping:
            if bin_.uncertain:
                return Suspend(
                    "blocked", "REJECT_UNCONFIRMED", f"reject bin: part {bin_.uncertain} unconfirmed"
                )
            return Suspend("blocked", "REJECT_BIN_FULL", "reject bin is full")
        intent = Intent("reject", part.part_id)
        part.intent = intent
        return Reject(part.part_id, intent)

    def _reserve_part_id(self) -> str:
        return f"{self.settings.lot_id}-{self.memory.part_seq + 1:05d}"

    # --- results -------------------------------------------------------------------------------------------

    def seen(self, image_counts: FeederCounts, targets: tuple) -> MachineAction | None:
        """A feeder image was analysed: choose pick or a feeder motion."""
        s = self.settings
        if self.last_feeder_action is Action.DISPENSE and image_counts.total == 0:
            self.empty_dispenses += 1
        elif image_counts.total > 0:
            self.empty_dispenses = 0
        self.last_feeder_action = None
        if self.empty_dispenses >= s.max_empty_dispenses:
            return Suspend(
                "starved",
                "HOPPER_EMPTY",
                f"no washers after {self.empty_dispenses} dispenses: refill the hopper",
            )
        decision = self.strategy.decide(self.feeder_counts(image_counts))
        self.last_decision = decision
        if decision.action is not Action.PICK and self.flips_since_pick >= s.max_flips_without_pick:
            msg = f"{self.flips_since_pick} flips without a pickable washer"
            self.flips_since_pick = self.flips_since_dispense = 0
            self.failed_picks = 0
            return Hold("FLIP_BUDGET", msg)
        self.decision = decision
        if decision.action is Action.PICK:
            self.target = targets[0]
            self.step = "pick"
        elif decision.action in (Action.FLIP, Action.FLIP_FORWARD, Action.FLIP_BACKWARD):
            self.step = "flip"
        else:
            self.step = "feed"
        return None

    def background_decision(self, image_counts: FeederCounts) -> Decision | None:
        """The look-ahead's question while the robot is away: a feeder motion to run now, or None (keep the
        image for the next identify)."""
        if image_counts.total == 0 and self.last_feeder_action is Action.DISPENSE:
            return None  # an empty dispense: the main path counts it (starvation)
        decision = self.strategy.decide(self.feeder_counts(image_counts))
        if (
            decision.action is Action.PICK
            or self.flips_since_pick + 1 >= self.settings.max_flips_without_pick
        ):
            return None
        return decision

    def counts_after_pick(self, image_counts: FeederCounts) -> FeederCounts:
        """The counts of the image a washer was just picked from, less that washer (a pickable, correct one):
        what the look-ahead decides a background feeder motion from while the arm still hides the surface."""
        if image_counts.pickable_correct == 0:
            return image_counts
        return dataclasses.replace(
            image_counts,
            pickable_correct=image_counts.pickable_correct - 1,
            correct=image_counts.correct - 1,
            total=image_counts.total - 1,
        )

    def fed(self, decision: Decision) -> None:
        """A feeder motion completed (main path or look-ahead)."""
        name = decision.action.value
        self.counts.feeder_actions[name] = self.counts.feeder_actions.get(name, 0) + 1
        self.moves_since_pick += 1
        if decision.action in (Action.FLIP, Action.FLIP_FORWARD, Action.FLIP_BACKWARD):
            self.flips_since_pick += 1
            self.flips_since_dispense += 1
        elif decision.action is Action.DISPENSE:
            self.flips_since_dispense = 0
        self.last_feeder_action = decision.action
        if self.decision is decision:
            self.decision = None
            self.step = "identify"

    def starved_probe(self) -> Decision:
        """While starved: the table's answer for an empty surface (a dispense)."""
        return self.strategy.decide(FeederCounts(total=0, empty_dispenses=self.empty_dispenses))

    def refilled(self) -> None:
        self.empty_dispenses = 0

    def picked(self, part_present: bool) -> tuple[int, int, int] | Hold | None:
        """The gripper closed on the target and departed. Returns ``(attempts, flips, moves)`` for the part's
        record when a washer is held, a :class:`Hold` when the pick budget is spent, None for a retry."""
        part = self.in_flight
        assert part is not None and part.intent is not None and part.intent.kind == "pick"
        self.target = None
        self.decision = None
        if not part_present:
            self.memory.in_flight = None
            self.counts.picks_failed += 1
            self.failed_picks += 1
            self.step = "identify"
            if self.failed_picks >= self.settings.max_failed_picks:
                msg = f"{self.failed_picks} picks in a row found no part in the gripper (io part_present off)"
                self.flips_since_pick = self.flips_since_dispense = 0
                self.failed_picks = 0
                return Hold("PICK_BUDGET", msg)
            return None
        record = (self.failed_picks + 1, self.flips_since_pick, self.moves_since_pick)
        self.failed_picks = self.flips_since_pick = self.flips_since_dispense = self.moves_since_pick = 0
        self._confirm_pick(part)
        self.step = "inspect"
        return record

    def _confirm_pick(self, part: InFlight) -> None:
        part.held = True
        part.intent = None
        n = int(part.part_id.rsplit("-", 1)[1])
        self.memory.part_seq = max(self.memory.part_seq, n)

    def inspected(self, verdict: str, defects: Iterable[str]) -> None:
        part = self.in_flight
        assert part is not None and part.held
        part.verdict = verdict
        part.defects = tuple(defects)
        part.inspected = True
        self.step = "palletize"

    def released(self, part_present: bool) -> Fault | None:
        """The fingers opened over the destination of the current intent."""
        part = self.in_flight
        assert part is not None and part.intent is not None
        if part_present:
            return Fault("io", "PART_STUCK", f"part {part.part_id} still in the gripper after release")
        self._deliver(part, part.intent)
        self.step = "identify"
        return None

    def held_check(self, part_present: bool) -> Fault | None:
        """Before the washer in hand is inspected or let go of, the sensor must still see it. Gone: the fingers
        do not open (nothing is placed or counted, the destination's intent is dropped) and the unit faults;
        Clear reconciles (still gone: lost; back, as after a sensor glitch: it continues)."""
        part = self.in_flight
        if part is None or not part.held or part_present:
            return None
        part.intent = None
        return Fault(
            "io",
            "PART_MISSING",
            f"part {part.part_id} is not in the gripper before {self.step} (io part_present off: dropped, or "
            "the sensor fails)",
        )

    def _deliver(self, part: InFlight, intent: Intent) -> None:
        if intent.kind == "place":
            self.memory.pallet.occupied[intent.slot] = part.part_id
            part.destination = f"pallet {intent.pallet_id} slot {intent.slot[0]},{intent.slot[1]}"
        else:
            self.memory.reject_bin.count += 1
            part.destination = "reject bin"
        part.intent = None
        self._count_done(part.part_id, good=intent.kind == "place")
        self.memory.in_flight = None

    def _count_done(self, part_id: str, *, good: bool) -> None:
        # a washer of an earlier lot (found in the gripper after a restart) is finished but not counted here
        if part_id.startswith(f"{self.settings.lot_id}-"):
            self.counts.parts_done += 1
            self.counts.good += good
            self.counts.reject += not good

    def failed(self, action: DeviceAction) -> None:
        """A device fault interrupted ``action``: what the washer did is unknown until :meth:`reconcile`."""
        if isinstance(action, Feed):
            self.decision = None
            self.step = "identify"
        elif isinstance(action, Look):
            self.step = "identify"

    # --- after a fault or a restart ------------------------------------------------------------------------

    def reconcile(self, part_present: bool, *, adopt_id: str | None = None) -> list[Finding]:
        """Where is the washer in flight? Decided from the part-present sensor and the open intent."""
        part = self.in_flight
        if part is None:
            if not part_present:
                return []
            pid = adopt_id or self._reserve_part_id()
            self.memory.in_flight = InFlight(pid, None, held=True)
            self._confirm_pick(self.memory.in_flight)
            self.step = "inspect"
            return [Finding("found", pid, f"a washer was in the gripper with no record: traced as {pid}")]
        intent = part.intent
        if part_present:
            if intent is not None and intent.kind == "pick":
                self._confirm_pick(part)
                self.step = "inspect"
                return [Finding("pick_confirmed", part.part_id, f"part {part.part_id} is in the gripper")]
            part.intent = None  # a place/reject that did not happen: the washer is still held
            part.held = True
            self.step = "palletize" if part.inspected else "inspect"
            return [Finding("continues", part.part_id, f"part {part.part_id} is still in the gripper")]
        if intent is not None and intent.kind == "pick":
            self.memory.in_flight = None
            self.step = "identify"
            return [Finding("pick_missed", part.part_id, f"pick of {part.part_id} did not take a washer")]
        if intent is not None and intent.kind in ("place", "reject"):
            q = (
                Question(part.part_id, "slot", intent.pallet_id, intent.slot)
                if intent.kind == "place"
                else Question(part.part_id, "bin")
            )
            if intent.kind == "place":
                self.memory.pallet.uncertain[intent.slot] = part.part_id
            else:
                self.memory.reject_bin.uncertain = part.part_id
            self.questions.append(q)
            self.memory.in_flight = None
            self.step = "identify"
            return [Finding("ask", part.part_id, q.text, q)]
        self.memory.in_flight = None
        self.counts.lost += 1
        self.step = "identify"
        return [Finding("lost", part.part_id, f"part {part.part_id} is no longer in the gripper")]

    def answer(self, question: Question, there: bool) -> Finding:
        """The operator's answer to ``question``: the part is where it was meant to go (``there``) or not (lost)."""
        self.questions = [q for q in self.questions if q != question]
        if question.where == "slot":
            self.memory.pallet.uncertain.pop(question.slot, None)
            if there:
                self.memory.pallet.occupied[question.slot] = question.part_id
        else:
            self.memory.reject_bin.uncertain = None
            if there:
                self.memory.reject_bin.count += 1
        if there:
            self._count_done(question.part_id, good=question.where == "slot")
            return Finding("delivered", question.part_id, f"operator: part {question.part_id} is there")
        self.counts.lost += 1
        return Finding("lost", question.part_id, f"operator: part {question.part_id} is not there")

    # --- operator actions on physical state ----------------------------------------------------------------

    def pallet_exchanged(self, new_pallet_id: int) -> None:
        if self.memory.pallet.uncertain:
            raise ValueError(
                f"pallet {self.memory.pallet.pallet_id} has unconfirmed slots: answer them before exchanging"
            )
        p = self.memory.pallet
        self.memory.pallet = PalletMap(new_pallet_id, p.rows, p.cols)

    def bin_emptied(self) -> None:
        if self.memory.reject_bin.uncertain:
            raise ValueError("the reject bin has an unconfirmed drop: answer it before emptying")
        self.memory.reject_bin.count = 0
