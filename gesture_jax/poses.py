"""Still starts and endings: blend a clip's first / last frames into a pose, for chaining clips.

The blend runs on the joints' local rotations (geodesic interpolation from the clip's rotation
towards the pose's, weight ``½ (1 + cos(π k / N))`` at the k-th of N frames from the end of the
clip), and linearly on position channels. Blending rotations rather than positions keeps every
frame on the skeleton (bone lengths exact), reaches the pose exactly at the clip's first / last
frame, and turns each joint monotonically along one arc, with zero speed at both ends of the
blend.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from gesture_jax import kinematics
from gesture_jax.bvh import Clip

POSES = ("rest", "mean")


def rest_values(skeleton: Clip) -> np.ndarray:
    """Channel values (C,) of the rest pose: every rotation zero, translations at the OFFSETs."""
    values = np.zeros(skeleton.num_channels)
    for j, joint in enumerate(skeleton.joints):
        for k, c in enumerate(joint.channels):
            if c.endswith("position"):
                values[skeleton.channel_starts[j] + k] = joint.offset["XYZ".index(c[0])]
    return values


def _weights(frames: int, n: int) -> np.ndarray:
    """Pose weight per frame from the clip's first frame: 1 at frame 0, 0 from frame n on."""
    k = np.arange(frames)
    return np.where(k < n, 0.5 * (1.0 + np.cos(np.pi * np.minimum(k, n) / max(n, 1))), 0.0)


def blend_ends(
    clip: Clip,
    start: np.ndarray | None = None,
    end: np.ndarray | None = None,
    frames: int = 10,
) -> Clip:
    """``clip`` with its first ``frames`` frames blended from pose ``start`` and its last ones into
    pose ``end`` (channel values (C,) on the clip's skeleton; ``None``: leave that end alone).

    Frame 0 is ``start`` and the last frame ``end``; the blends are shortened to
    ``(T − 1) // 2`` frames when both would overlap (a one-frame clip takes ``end``).
    """
    if frames < 1:
        raise ValueError(f"frames must be at least 1, got {frames}")
    t = clip.num_frames
    n = min(frames, (t - 1) // 2 if start is not None and end is not None else t - 1)
    weight = np.zeros((t, 2))
    if start is not None:
        weight[:, 0] = _weights(t, n) if n else (np.arange(t) == 0)
    if end is not None:
        weight[:, 1] = (_weights(t, n) if n else (np.arange(t) == 0))[::-1]
    values = clip.values.copy()
    starts = clip.channel_starts
    for pose, w in ((start, weight[:, 0]), (end, weight[:, 1])):
        if pose is None:
            continue
        pose = np.asarray(pose, dtype=np.float64)
        for j, joint in enumerate(clip.joints):
            cols = starts[j] + np.arange(len(joint.channels))
            rot = [c for c, name in zip(cols, joint.channels) if name.endswith("rotation")]
            pos = [c for c, name in zip(cols, joint.channels) if name.endswith("position")]
            values[:, pos] += w[:, None] * (pose[pos] - values[:, pos])
            if not rot:
                continue
            axes = "".join(name[0] for name in joint.channels if name.endswith("rotation"))
            now = kinematics.euler_matrices(axes, values[:, rot])
            goal = kinematics.euler_matrices(axes, pose[rot][None])
            step = Rotation.from_matrix(np.swapaxes(now, -1, -2) @ goal).as_rotvec()
            blended = now @ Rotation.from_rotvec(w[:, None] * step).as_matrix()
            values[:, rot] = kinematics.matrices_to_channels(blended, axes)
    return clip.with_values(values)
