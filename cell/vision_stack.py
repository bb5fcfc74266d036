"""What the cell sees: the vision pipeline configured for one recipe and one calibrated cell.

``VisionStack`` turns a feeder image into counts for the decision table and pick targets in robot
coordinates, and a close-up into a verdict. It holds no device and no state besides its configuration, so
it can run in a worker thread while the robot moves.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from adapters.protocols import Pose
from cell.core.strategy import FeederCounts
from cell.plan import RecipePlan
from vision.calibration import Calibration
from vision.errors import VisionInputError
from vision.identify import Identification, IdentifyParams, identify
from vision.teeth import Inspection, InspectParams, ToothNominal, inspect_closeup


@dataclass(frozen=True)
class Target:
    """A washer chosen for picking. ``feeder_mm`` in the feeder plane, ``robot_pose`` at the feeder plane
    (z of the surface; the controller adds the pick height)."""

    x_px: float
    y_px: float
    feeder_mm: tuple[float, float]
    robot_pose: Pose
    orientation: str
    score: float | None
    image_ref: str
    t_seen: float

    @classmethod
    def unknown(cls) -> Target:
        """A part whose pick is unknown (found in the gripper after an intervention)."""
        return cls(
            float("nan"),
            float("nan"),
            (float("nan"), float("nan")),
            Pose(0, 0, 0),
            "unknown",
            None,
            "",
            time.time(),
        )


@dataclass(frozen=True)
class FeederView:
    counts: FeederCounts  # image counts; the controller adds its context counters
    targets: tuple[Target, ...]  # best first
    identification: Identification
    orientations: tuple  # per washer, aligned with identification.washers
    image_ref: str


@dataclass(frozen=True)
class InspectionView:
    ok_image: bool
    error: str | None
    verdict: str | None
    defect_kinds: tuple[str, ...]
    defects_json: list
    teeth_json: list
    tooth_count: int | None
    inspection: Inspection | None = None  # the full result, for drawing the overlay


class VisionStack:
    def __init__(
        self, plan: RecipePlan, orientation_model, calibration: Calibration, *, camera_name: str = "feeder"
    ) -> None:
        self.plan = plan
        self.identify_params: IdentifyParams = plan.feeder_identify()
        self.model = orientation_model
        self.calibration = calibration
        self.inspect_params: InspectParams = plan.inspect
        self.nominal: ToothNominal = plan.nominal
        self.tool_ypr_deg = plan.tool_ypr_deg
        self.camera_name = camera_name

    def see_feeder(self, image: np.ndarray, frame_id: int = 0) -> FeederView:
        t_seen = time.time()
        ident = identify(image, self.identify_params)
        orientations = (
            # at the model's own threshold, tuned on held-out images when it was trained (cell.training)
            tuple(self.model.predict(image, ident)) if self.model is not None and ident.washers else ()
        )
        labels = [o.label for o in orientations] if orientations else ["unknown"] * len(ident.washers)
        scores = [o.score for o in orientations] if orientations else [None] * len(ident.washers)
        correct = [i for i, lab in enumerate(labels) if lab == "correct"]
        pickable = [i for i in correct if ident.washers[i].pickable]
        # A touching cluster is one entry of the washer list: it counts with its estimated size instead.
        in_list = sum(1 for c in ident.clusters if c.kind == "touching")
        piled = sum(c.est_washers for c in ident.clusters)
        counts = FeederCounts(
            pickable_correct=len(pickable),
            correct=len(correct),
            incorrect=sum(1 for lab in labels if lab == "incorrect"),
            unknown=sum(1 for lab in labels if lab == "unknown"),
            total=len(ident.washers) - in_list + piled,
            clusters=len(ident.clusters),
            piled=piled,
        )
        ref = f"{self.camera_name}:{frame_id}"
        targets: list[Target] = []
        if pickable:
            pts = np.array([[ident.washers[i].x_px, ident.washers[i].y_px] for i in pickable])
            mm = self.calibration.pixel_to_feeder_mm(pts)
            for i, (u, v) in zip(pickable, mm, strict=True):
                x, y, z = self.calibration.feeder_mm_to_robot(float(u), float(v), 0.0)
                w = ident.washers[i]
                targets.append(
                    Target(
                        w.x_px,
                        w.y_px,
                        (float(u), float(v)),
                        Pose(x, y, z, *self.tool_ypr_deg),
                        labels[i],
                        scores[i],
                        ref,
                        t_seen,
                    )
                )
            # most confident first: a false positive is a failed pick
            targets.sort(key=lambda t: -(t.score if t.score is not None else 0.0))
        return FeederView(counts, tuple(targets), ident, orientations, ref)

    def inspect(self, image: np.ndarray) -> InspectionView:
        try:
            result = inspect_closeup(image, self.inspect_params, self.nominal)
        except VisionInputError as exc:
            return InspectionView(False, str(exc), None, (), [], [], None)
        d = result.to_dict()
        kinds = tuple(sorted({x.kind for x in result.defects}))
        return InspectionView(
            True, None, result.verdict, kinds, d["defects"], d["teeth"], result.tooth_count, result
        )
