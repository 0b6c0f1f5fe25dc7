"""Contact-safety monitor on the tactile markers, as on the paper's real robot.

Every tactile frame (30 Hz) is checked against three rules; the first that fires halts the
motion and is reported under ``("next", "safety")``:

- ``SLIP``: while carrying a part, the markers slide faster than ``slip_speed`` (mm/s);
- ``EXCESS_FORCE``: a pad's normal force exceeds ``max_normal_force`` (N);
- ``CONTACT_LOST``: a part held at the start of the motion is no longer touched by either pad
  while the gripper is still closed.

Examples:
    >>> from torchrl_test.envs.safety import SafetyMonitor, SafetyRule
    >>> SafetyMonitor(max_normal_force=20.0).max_normal_force
    20.0
    >>> SafetyRule(2).name
    'EXCESS_FORCE'
"""

from __future__ import annotations

import enum

import numpy as np

__all__ = ["SafetyRule", "SafetyMonitor"]


class SafetyRule(enum.IntEnum):
    NONE = 0
    SLIP = 1
    EXCESS_FORCE = 2
    CONTACT_LOST = 3


class SafetyMonitor:
    """Checks tactile frames against the contact-safety rules."""

    def __init__(self, *, slip_speed: float = 25.0, max_normal_force: float = 25.0, enabled: bool = True):
        if slip_speed <= 0 or max_normal_force <= 0:
            raise ValueError(f"safety thresholds must be > 0, got slip_speed={slip_speed}, max_normal_force={max_normal_force}")
        self.slip_speed = float(slip_speed)
        self.max_normal_force = float(max_normal_force)
        self.enabled = enabled
        self.reset()

    def reset(self) -> None:
        self.carrying = False
        self.closing = False
        self.message = ""
        self.last_rule = SafetyRule.NONE

    def start_move(self, grip: float, cell) -> None:
        """Called when a motion starts: remember whether a part is being carried."""
        self.closing = grip > 0
        self.carrying = self.closing and cell.grasped

    def check(self, tactile: np.ndarray, pad_force: np.ndarray, cell) -> SafetyRule:
        rule, message = SafetyRule.NONE, ""
        if self.enabled:
            force = float(np.max(pad_force))
            slip = float(np.max(tactile[:, 3] * (tactile[:, 0] > 0)))
            if force > self.max_normal_force:
                rule, message = SafetyRule.EXCESS_FORCE, f"pad normal force {force:.1f} N > {self.max_normal_force} N"
            elif self.carrying and slip > self.slip_speed:
                rule, message = SafetyRule.SLIP, f"marker slip {slip:.1f} mm/s > {self.slip_speed} mm/s"
            elif self.carrying and self.closing and not any(cell.leg_contacts()):
                rule, message = SafetyRule.CONTACT_LOST, "the carried part left both pads"
        self.last_rule, self.message = rule, message
        return rule
