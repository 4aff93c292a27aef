"""BVH read/write: hierarchy, channels, frames — nothing else.

CONTRACT (implementation pending): ``read(path) -> Clip`` and ``write(clip, path)``.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Joint:
    """One node of the hierarchy in file order. End Sites have no channels."""

    name: str  # End Sites are named after their parent: "LeftHand_End"
    parent: int  # index into Clip.joints; -1 for the root
    offset: np.ndarray  # (3,) float64, in the file's units
    channels: tuple[str, ...]  # e.g. ("Zrotation", "Xrotation", "Yrotation"); () for End Sites
    is_end_site: bool = False


@dataclasses.dataclass(frozen=True)
class Clip:
    """A parsed BVH file: skeleton plus per-frame channel values (degrees / file units)."""

    joints: tuple[Joint, ...]
    frame_time: float  # seconds per frame
    values: np.ndarray  # (T, C) float64, columns in file channel order

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def parents(self) -> np.ndarray:
        return np.array([j.parent for j in self.joints], dtype=np.int64)

    @property
    def offsets(self) -> np.ndarray:
        return np.stack([np.asarray(j.offset, dtype=np.float64) for j in self.joints])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def num_frames(self) -> int:
        return int(self.values.shape[0])

    @property
    def channel_starts(self) -> np.ndarray:
        """Column of each joint's first channel in ``values`` (End Sites: where they would start)."""
        counts = np.array([len(j.channels) for j in self.joints], dtype=np.int64)
        return np.concatenate([[0], np.cumsum(counts)[:-1]])
