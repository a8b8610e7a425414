"""How a command reads a dataset's frames (its `--camera` and `--frame-offset`): one sub-config shared by
every command that reads a dataset (a module of its own: the CLI imports it without the data stack)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional


@dataclass
class ReadOptions:
    """Which frames a dataset gives: the LeRobot camera, and EPIC-KITCHENS' frame offset."""

    camera: Optional[str] = None
    """LeRobot video feature key, e.g. observation.images.corner (default: the first)."""
    frame_offset: int = 0
    """EPIC-KITCHENS only: 1 reads every frame one index late, as the original release did."""

    def given(self) -> bool:
        """Either is set (a command that reads no dataset refuses them)."""
        return self.camera is not None or self.frame_offset != 0
