"""Blending a clip's ends into a pose: exact end frames, a monotone smooth ease, the rest kept."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gesture_jax import kinematics, poses, synthetic
from gesture_jax.bvh import Clip


@pytest.fixture(scope="module")
def clip() -> Clip:
    return synthetic.utterance(np.random.default_rng(2), 3.0, fps=20)[1]


def _local(clip: Clip, name: str) -> np.ndarray:
    j = clip.joint_index(name)
    joint = clip.joints[j]
    axes = "".join(c[0] for c in joint.channels if c.endswith("rotation"))
    cols = [
        clip.channel_starts[j] + k for k, c in enumerate(joint.channels) if c.endswith("rotation")
    ]
    return kinematics.euler_matrices(axes, clip.values[:, cols])


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(np.swapaxes(a, -1, -2) @ b).magnitude()


def test_rest_pose_is_the_offsets(clip):
    rest = clip.with_values(poses.rest_values(clip)[None])
    expected = np.zeros((len(clip.joints), 3))
    for j, joint in enumerate(clip.joints):
        expected[j] = joint.offset + (expected[joint.parent] if joint.parent >= 0 else 0.0)
    np.testing.assert_allclose(kinematics.positions(rest)[0], expected, atol=1e-12)


def test_ends_are_the_poses_and_the_middle_is_kept(clip):
    rest = poses.rest_values(clip)
    other = clip.values[len(clip.values) // 2]
    out = poses.blend_ends(clip, start=rest, end=other, frames=12)
    pos, orig = kinematics.positions(out), kinematics.positions(clip)
    np.testing.assert_allclose(
        pos[0], kinematics.positions(clip.with_values(rest[None]))[0], atol=1e-9
    )
    np.testing.assert_allclose(pos[-1], orig[len(clip.values) // 2], atol=1e-9)
    np.testing.assert_allclose(pos[12:-12], orig[12:-12], atol=1e-9)
    assert not np.allclose(pos[:12], orig[:12], atol=1.0)


def test_blend_is_monotone_and_smooth(clip):
    """Each joint turns from the pose back to the clip by the fraction w(k) of the arc between
    them, and w falls monotonically from 1 to 0 with at most the cosine ease's slope π / (2N)."""
    n = 16
    rest = poses.rest_values(clip)
    out = poses.blend_ends(clip, start=rest, frames=n)
    for name in ("LeftArm", "RightForeArm", "Spine2"):
        before, after = _local(clip, name), _local(out, name)
        goal = _local(clip.with_values(rest[None]), name)
        w = _angle(before[: n + 1], after[: n + 1]) / _angle(before[: n + 1], goal)
        assert w[0] == pytest.approx(1.0) and w[-1] == pytest.approx(0.0, abs=1e-9)
        assert np.all(np.diff(w) <= 1e-9)
        assert np.abs(np.diff(w)).max() <= np.pi / (2 * n) * 1.001


def test_short_clips_do_not_overlap(clip):
    short = clip.with_values(clip.values[:5])
    start, end = poses.rest_values(clip), clip.values[40]
    out = kinematics.positions(poses.blend_ends(short, start=start, end=end, frames=10))
    np.testing.assert_allclose(
        out[0], kinematics.positions(clip.with_values(start[None]))[0], atol=1e-9
    )
    np.testing.assert_allclose(
        out[-1], kinematics.positions(clip.with_values(end[None]))[0], atol=1e-9
    )
