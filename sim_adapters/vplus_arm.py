"""The simulated Viper's arm as both V+ servers see it: the home pose and joints, the reachable box and the
tool-frame composition ``pose : TRANS(rel)`` (``sim_adapters.vplus_sim`` and ``sim_adapters.vplus_vm`` share it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vision.calibration import matrix_to_zyz, zyz_to_matrix

__all__ = ["DEFAULT_HOME_POSE", "HOME_JOINTS_DEG", "ReachBox", "Vec6", "compose_tool"]

Vec6 = tuple[float, float, float, float, float, float]

HOME_JOINTS_DEG: Vec6 = (0.0, -90.0, 180.0, 0.0, 90.0, 0.0)  # AdeptServer movehome precision point
DEFAULT_HOME_POSE: Vec6 = (400.0, 0.0, 300.0, 0.0, 180.0, 0.0)


@dataclass(frozen=True)
class ReachBox:
    """Poses the simulated robot can reach (mm). Outside -> ``E_UNREACHABLE`` (legacy: the task dies)."""

    x_min_mm: float = -850.0
    x_max_mm: float = 850.0
    y_min_mm: float = -850.0
    y_max_mm: float = 850.0
    z_min_mm: float = -300.0
    z_max_mm: float = 1050.0

    def contains(self, pose: Vec6) -> bool:
        x, y, z = pose[:3]
        return (
            self.x_min_mm <= x <= self.x_max_mm
            and self.y_min_mm <= y <= self.y_max_mm
            and self.z_min_mm <= z <= self.z_max_mm
        )


# -- ZYZ' transformations: the V+ TRANS / DECOMPOSE conventions of vision.calibration --------------------


def compose_tool(pose: Vec6, rel: Vec6) -> Vec6:
    """``pose : TRANS(rel)`` - ``rel`` expressed in the tool frame of ``pose``."""
    r = zyz_to_matrix(*pose[3:])
    p = np.array(pose[:3]) + r @ np.array(rel[:3])
    # A pure translation keeps the Euler angles as given (no decomposition at the pitch 0/180 singularity).
    pure_translation = all(abs(a) < 1e-12 for a in rel[3:])
    angles = pose[3:] if pure_translation else matrix_to_zyz(r @ zyz_to_matrix(*rel[3:]))
    return (float(p[0]), float(p[1]), float(p[2]), *(float(a) for a in angles))  # type: ignore[return-value]
