"""Forward kinematics against hand-worked answers and scipy; positions → rotations round trips."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gesture_jax import bvh, kinematics
from gesture_jax.bvh import Clip, Joint

ORDERS = ["".join(p) for p in itertools.permutations("XYZ")]


def _j(name, parent, offset, channels=(), end=False):
    return Joint(name, parent, np.asarray(offset, dtype=np.float64), tuple(channels), end)


def _rot(axes):
    return tuple(f"{a}rotation" for a in axes)


def _scipy_positions(clip, root_translation=True):
    """Independent FK: one scipy Rotation per joint (vectorised over frames), offsets replaced
    component-wise by position channels."""
    starts = clip.channel_starts
    rots, pos = [], []
    for j, joint in enumerate(clip.joints):
        trans = np.tile(joint.offset, (clip.num_frames, 1))
        rot_cols = []
        for k, name in enumerate(joint.channels):
            if name.endswith("position") and (joint.parent >= 0 or root_translation):
                trans[:, "XYZ".index(name[0])] = clip.values[:, starts[j] + k]
            if name.endswith("rotation"):
                rot_cols.append(k)
        if rot_cols:
            order = "".join(joint.channels[k][0] for k in rot_cols)
            local = Rotation.from_euler(
                order, clip.values[:, starts[j] + np.array(rot_cols)], degrees=True
            )
        else:
            local = Rotation.identity(clip.num_frames)
        if joint.parent < 0:
            rots.append(local)
            pos.append(trans)
        else:
            pos.append(pos[joint.parent] + rots[joint.parent].apply(trans))
            rots.append(rots[joint.parent] * local)
    return np.stack(pos, axis=1)


@pytest.mark.parametrize(
    "axis, offset, expected",
    [
        ("Z", [1, 0, 0], [0, 1, 0]),
        ("X", [0, 1, 0], [0, 0, 1]),
        ("Y", [0, 0, 1], [1, 0, 0]),
    ],
)
def test_quarter_turn_about_each_axis(axis, offset, expected):
    clip = Clip(
        (_j("root", -1, [0, 0, 0], _rot(axis)), _j("root_End", 0, offset, end=True)),
        0.1,
        np.array([[90.0]]),
    )
    np.testing.assert_allclose(kinematics.positions(clip)[0], [[0, 0, 0], expected], atol=1e-12)


def test_chained_rotations_and_translation():
    joints = (
        _j("root", -1, [5, 0, 0], ("Xposition", "Yposition", "Zposition", "Zrotation")),
        _j("arm", 0, [1, 0, 0], _rot("Z")),
        _j("arm_End", 1, [1, 0, 0], end=True),
    )
    clip = Clip(joints, 0.1, np.array([[0, 0, 0, 90, 90], [10, 20, 30, 0, -90]], dtype=float))
    pos = kinematics.positions(clip)
    # frame 0: root at the origin (position channels replace the OFFSET), arm up, hand turned back
    np.testing.assert_allclose(pos[0], [[0, 0, 0], [0, 1, 0], [-1, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(pos[1], [[10, 20, 30], [11, 20, 30], [11, 19, 30]], atol=1e-12)
    # without root translation the root stays at its OFFSET but still turns
    fixed = kinematics.positions(clip, root_translation=False)
    np.testing.assert_allclose(fixed[0], [[5, 0, 0], [5, 1, 0], [4, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(fixed[1], [[5, 0, 0], [6, 0, 0], [6, -1, 0]], atol=1e-12)


@pytest.mark.parametrize("order", ORDERS)
def test_every_rotation_order_matches_scipy(order):
    rng = np.random.default_rng(ORDERS.index(order))
    angles = rng.uniform(-180, 180, size=(20, 3))
    # a position channel in the middle of the rotations must not disturb the rotation order
    channels = (f"{order[0]}rotation", "Yposition", f"{order[1]}rotation", f"{order[2]}rotation")
    values = np.column_stack([angles[:, 0], rng.normal(size=20), angles[:, 1], angles[:, 2]])
    clip = Clip(
        (
            _j("root", -1, [0, 4, 0], channels),
            _j(
                "child",
                0,
                [1, 2, 3],
                _rot("ZXY"),
            ),
            _j("child_End", 1, [0, 0, 2], end=True),
        ),
        0.1,
        np.column_stack([values, np.zeros((20, 3))]),
    )
    pos = kinematics.positions(clip)
    expected = Rotation.from_euler(order, angles, degrees=True).apply([1, 2, 3])
    np.testing.assert_allclose(
        pos[:, 0], np.column_stack([np.zeros(20), values[:, 1], np.zeros(20)])
    )
    np.testing.assert_allclose(pos[:, 1] - pos[:, 0], expected, atol=1e-12)
    np.testing.assert_allclose(
        kinematics.euler_matrices(order, angles),
        Rotation.from_euler(order, angles, degrees=True).as_matrix(),
        atol=1e-12,
    )


@pytest.mark.parametrize("order", ORDERS)
def test_matrices_to_channels_matches_scipy(order):
    """Euler angles of rotation matrices equal scipy's as_euler (an independent implementation),
    modulo 360°, and stay continuous over frames."""
    rotations = Rotation.random(2000, random_state=3)
    got = kinematics.matrices_to_channels(rotations.as_matrix(), order)
    want = rotations.as_euler(order, degrees=True)
    turn = (got - want + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(turn, 0.0, atol=1e-9)
    np.testing.assert_array_less(np.abs(np.diff(got, axis=0)), 180.0)  # unwrapped


@pytest.mark.parametrize("order", ORDERS)
def test_matrices_to_channels_reproduces_perturbed_and_locked_rotations(order):
    """Matrices with a float32 computation's error, at, next to and far from gimbal lock (the
    middle angle ±90°), convert to angles whose rotation is the true one within the error's
    bound. (A fit's float32 rotations carry absolute errors in every entry, tiny entries
    included: near lock, angles read from those alone lose the sum of the outer two.)

    Rounding to float32 and an absolute error of up to 2⁻²⁴ move each entry by at most 2⁻²³
    (|entries| ≤ 1), the matrix by ε ≤ 3 · 2⁻²³ (Frobenius). The pivoted quaternion's components
    are sums of entries with |coefficients| ≤ 2 summing ≤ 4, so it moves by ≤ 2ε of a norm ≥ 2
    (4 × its largest component, ≥ 1/2), and by ≤ 2ε once normalised; the rotation matrix,
    quadratic in it with derivatives ≤ 4, by ≤ 8ε."""
    rng = np.random.default_rng(4)
    angles = rng.uniform(-180.0, 180.0, (600, 3))
    angles[:400, 1] = np.where(np.arange(400) % 2, 90.0, -90.0)  # locked
    angles[200:400, 1] += rng.normal(0.0, 1e-4, 200)  # next to it
    truth = kinematics.euler_matrices(order, angles)
    noisy = truth.astype(np.float32).astype(np.float64)
    noisy += rng.uniform(-(2.0**-24), 2.0**-24, noisy.shape)
    back = kinematics.euler_matrices(order, kinematics.matrices_to_channels(noisy, order))
    np.testing.assert_array_less(np.abs(back - truth), 8 * 3 * 2.0**-23)


@pytest.mark.parametrize("name, frames", [("067_Speech_2_x_1_0.bvh", 200), ("cmu_example.bvh", 75)])
@pytest.mark.parametrize("root_translation", [True, False])
def test_real_files_match_scipy(real_data, name, frames, root_translation):
    clip = bvh.read(real_data / name)
    clip = clip.with_values(clip.values[:frames])
    pos = kinematics.positions(clip, root_translation=root_translation)
    assert pos.shape == (frames, len(clip.joints), 3) and pos.dtype == np.float64
    np.testing.assert_allclose(pos, _scipy_positions(clip, root_translation), atol=1e-9)
    if not root_translation:
        np.testing.assert_array_equal(
            pos[:, 0], np.broadcast_to(clip.joints[0].offset, (frames, 3))
        )


def test_zeggs_root_position_is_absolute(real_data):
    """ZEGGS: root OFFSET y = 87.04 and Yposition ≈ 87.3 — the hips stand ~87 cm up, not 174."""
    clip = bvh.read(real_data / "067_Speech_2_x_1_0.bvh")
    clip = clip.with_values(clip.values[:10])
    pos = kinematics.positions(clip)
    np.testing.assert_array_equal(pos[:, 0], clip.values[:, :3])
    assert 80 < pos[:, 0, 1].min() < 95


# ---------------------------------------------------------------- positions → rotations


@pytest.fixture(scope="module")
def zeggs_300(real_data):
    clip = bvh.read(real_data / "067_Speech_2_x_1_0.bvh")
    return clip.with_values(clip.values[:300])


@pytest.mark.parametrize("root_translation", [True, False])
def test_solve_rotations_reproduces_real_motion(zeggs_300, root_translation):
    target = kinematics.positions(zeggs_300, root_translation=root_translation)
    solved = kinematics.solve_rotations(zeggs_300, target, frame_time=0.05)
    assert solved.same_skeleton(zeggs_300) == [] and solved.frame_time == 0.05
    err = np.linalg.norm(kinematics.positions(solved) - target, axis=-1)
    assert err.max() < 1e-6  # measured ~1e-13 cm: exact up to rounding


def test_solve_rotations_survives_bvh_round_trip(zeggs_300, tmp_path):
    target = kinematics.positions(zeggs_300)
    bvh.write(kinematics.solve_rotations(zeggs_300, target), tmp_path / "solved.bvh")
    err = np.linalg.norm(kinematics.positions(bvh.read(tmp_path / "solved.bvh")) - target, axis=-1)
    assert (
        err.max() < 1e-3
    )  # six written decimals of a degree over ~1 m of chain: measured ~3e-6 cm


def test_solve_rotations_error_is_bounded_by_noise(zeggs_300):
    clean = kinematics.positions(zeggs_300)
    noise = np.random.default_rng(0).normal(0.0, 0.5, clean.shape)
    solved = kinematics.positions(kinematics.solve_rotations(zeggs_300, clean + noise))
    noise_norm = np.linalg.norm(noise, axis=-1)
    to_clean = np.linalg.norm(solved - clean, axis=-1)
    to_noisy = np.linalg.norm(solved - (clean + noise), axis=-1)
    # errors do not pile up along chains: measured 0.99x the mean noise, 1.06x its maximum
    assert to_clean.mean() < 1.15 * noise_norm.mean()
    assert to_clean.max() < 1.5 * noise_norm.max()
    assert to_noisy.mean() < 1.15 * noise_norm.mean()


def _synthetic(values):
    """Root and spine with non-collinear children (Kabsch), single-child joints (swing), a
    one-channel hinge, a leaf whose End Site sits at zero offset, several rotation orders."""
    joints = (
        _j(
            "root", -1, [0, 1, 0], ("Xposition", "Yposition", "Zposition") + _rot("ZXY")
        ),  # 0: cols 0-5
        _j("spine", 0, [0, 2, 0], _rot("YXZ")),  # 1: cols 6-8, children head + arm
        _j("head", 1, [0, 1, 0], _rot("XZY")),  # 2: cols 9-11
        _j("head_End", 2, [0, 0.5, 0.2], end=True),  # 3
        _j("arm", 1, [1, 0.5, 0], _rot("Z")),  # 4: col 12, one-channel hinge
        _j("elbow", 4, [2, 0, 0], _rot("ZYX")),  # 5: cols 13-15
        _j("elbow_End", 5, [1.5, 0, 0], end=True),  # 6
        _j("leg", 0, [0.5, -1, 0], _rot("XYZ")),  # 7: cols 16-18
        _j("foot", 7, [0, -2, 0.3], _rot("ZXY")),  # 8: cols 19-21, End Site at zero offset
        _j("foot_End", 8, [0, 0, 0], end=True),  # 9
        _j("tail", 0, [0, -0.2, -1], _rot("ZYX")),  # 10: cols 22-24
        _j("tail_End", 10, [0, 0, -1], end=True),  # 11
    )
    return Clip(joints, 1 / 30, values)


def test_solve_rotations_synthetic_skeleton():
    rng = np.random.default_rng(3)
    t = 40
    values = rng.uniform(-80, 80, size=(t, 25))
    values[:, :3] = rng.normal(size=(t, 3))
    values[5, 3:6] = [10, 90, -30]  # gimbal lock in the root's ZXY order
    values[6, 13:15] = [180, 0]  # elbow folded straight back: the swing is a half turn
    clip = _synthetic(values)
    target = kinematics.positions(clip)
    solved = kinematics.solve_rotations(clip, target)
    np.testing.assert_allclose(kinematics.positions(solved), target, atol=1e-9)
    # root and spine have non-collinear children: their rotations are determined and recovered
    for j in (0, 1):
        s, order = (
            solved.channel_starts[j],
            "".join(c[0] for c in clip.joints[j].channels if "rot" in c),
        )
        cols = slice(s + len(clip.joints[j].channels) - 3, s + len(clip.joints[j].channels))
        true = Rotation.from_euler(order, values[:, cols], degrees=True)
        got = Rotation.from_euler(order, solved.values[:, cols], degrees=True)
        assert (true.inv() * got).magnitude().max() < 1e-9
    # the hinge's single channel is recovered (swing about its only axis)
    np.testing.assert_allclose(
        np.cos(np.deg2rad(solved.values[:, 12] - values[:, 12])), 1.0, atol=1e-12
    )
    # single-child joints get zero twist: the local rotation axis is perpendicular to the bone
    for j, child in [(2, 3), (5, 6), (7, 8), (10, 11)]:
        s, order = solved.channel_starts[j], "".join(c[0] for c in clip.joints[j].channels)
        local = Rotation.from_euler(order, solved.values[:, s : s + 3], degrees=True)
        bone = clip.joints[child].offset / np.linalg.norm(clip.joints[child].offset)
        assert np.abs(local.as_rotvec() @ bone).max() < 1e-9
    # the leaf whose End Site sits on it is left unrotated
    np.testing.assert_allclose(solved.values[:, 19:22], 0.0, atol=1e-12)


def test_solve_rotations_rejects_wrong_shape(zeggs_300):
    with pytest.raises(ValueError, match=r"shape \(T, 96, 3\)"):
        kinematics.solve_rotations(zeggs_300, np.zeros((4, 95, 3)))
