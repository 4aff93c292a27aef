"""Retargeting: name matching, name maps, real and hand-made target skeletons."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gesture_jax import bvh, kinematics, retarget, synthetic
from gesture_jax.bvh import Clip, Joint
from gesture_jax.errors import BvhError, ConfigError

ROT = lambda axes: tuple(f"{a}rotation" for a in axes)
POS = ("Xposition", "Yposition", "Zposition")


def _j(name, parent, offset, channels=(), end=False):
    return Joint(name, parent, np.asarray(offset, dtype=np.float64), tuple(channels), end)


@pytest.fixture(scope="module")
def source() -> Clip:
    """Four seconds of synthetic gesture motion on the 64-node training skeleton, 20 fps."""
    return synthetic.utterance(np.random.default_rng(7), 4.0, fps=20)[1]


def _game_rig() -> Clip:
    """A hand-made rig: other names (engine, Mixamo and Max conventions), other channel orders
    (XYZ, ZXY, YXZ, 6-channel joints), 1.2× longer bones, arms in an A-pose (45° down), a joint
    the source lacks in the spine and an extra joint under the left hand."""
    a = np.array([np.cos(np.pi / 4), -np.sin(np.pi / 4), 0.0])
    joints = [
        _j("pelvis", -1, [0, 110, 0], POS + ROT("YXZ")),
        _j("spine_01", 0, [0, 10, -1], ROT("XYZ")),
        _j("spine_02", 1, [0, 12, 0], ROT("ZXY")),
        _j("chest", 2, [0, 25, 0], ROT("ZYX")),
        _j("neck", 3, [0, 14, 1], ROT("ZXY")),
        _j("mixamorig:Head", 4, [0, 11, 1], POS + ROT("ZXY")),
        _j("", 5, [0, 18, 1], end=True),
    ]
    for side, m, names in (
        ("l", 1.0, ("clavicle_l", "L_UpperArm", "lowerarm_l", "hand_l")),
        ("r", -1.0, ("clavicle_r", "R_UpperArm", "lowerarm_r", "hand_r")),
    ):
        base = len(joints)
        joints += [
            _j(names[0], 3, [4 * m, 10, 0], ROT("XYZ")),
            _j(names[1], base, [17 * m, 0, 0], POS + ROT("ZXY")),
            _j(names[2], base + 1, 34 * a * [m, 1, 1], ROT("YXZ")),
            _j(names[3], base + 2, 30 * a * [m, 1, 1], ROT("ZXY")),
            _j("", base + 3, 12 * a * [m, 1, 1], end=True),
        ]
        if side == "l":
            joints += [
                _j("prop_l", base + 3, [0, -5, 5], ROT("ZXY")),
                _j("", base + 5, [0, -9, 0], end=True),
            ]
    for names, m in (
        (("thigh_l", "calf_l", "foot_l"), 1.0),
        (("thigh_r", "calf_r", "foot_r"), -1.0),
    ):
        base = len(joints)
        joints += [
            _j(names[0], 0, [11 * m, -6, 0], ROT("ZXY")),
            _j(names[1], base, [0, -50, 0], ROT("XYZ")),
            _j(names[2], base + 1, [0, -48, 0], ROT("ZXY")),
            _j("", base + 2, [0, -8, 17], end=True),
        ]
    joints = tuple(
        j
        if not j.is_end_site
        else Joint(f"{joints[j.parent].name}_End", j.parent, j.offset, (), True)
        for j in joints
    )
    return Clip(joints, 1 / 30, np.zeros((1, sum(len(j.channels) for j in joints))))


def _root_relative(clip: Clip, positions: np.ndarray, name: str) -> np.ndarray:
    return positions[:, clip.joint_index(name)] - positions[:, 0]


def _assert_follows(source, out, pairs, min_corr=0.9):
    """Each named target joint moves like its source joint (root-relative, on every moving axis)."""
    sp, tp = kinematics.positions(source), kinematics.positions(out)
    for target_name, source_name in pairs:
        a = _root_relative(out, tp, target_name)
        b = _root_relative(source, sp, source_name)
        for k in range(3):
            if b[:, k].std() > 1.0:  # cm
                assert np.corrcoef(a[:, k], b[:, k])[0, 1] > min_corr, (target_name, "XYZ"[k])


def _assert_bones_and_rest(out: Clip, unmatched: list[str]):
    pos = kinematics.positions(out)
    lengths = np.linalg.norm(pos[:, 1:] - pos[:, out.parents[1:]], axis=-1)
    bones = np.linalg.norm(out.offsets[1:], axis=-1)
    np.testing.assert_allclose(lengths, np.broadcast_to(bones, lengths.shape), atol=1e-9)
    for name in unmatched:
        j = out.joint_index(name)
        joint = out.joints[j]
        cols = [
            out.channel_starts[j] + k
            for k, c in enumerate(joint.channels)
            if c.endswith("rotation")
        ]
        np.testing.assert_allclose(out.values[:, cols], 0.0, atol=1e-9)


@pytest.mark.parametrize(
    "name, key",
    [
        ("mixamorig:LeftArm", "left arm"),
        ("L_UpperArm", "left arm"),
        ("upperarm_l", "left arm"),
        ("Bip01 R Forearm", "right forearm"),
        ("lowerarm_r", "right forearm"),
        ("Spine_01", "spine 1"),
        ("Spine1", "spine 1"),
        ("index_01_l", "left index 1"),
        ("LeftHandIndex1", "left index 1"),
        ("DEF-thigh.L", "left upleg"),
        ("calf_r", "right leg"),
        ("pelvis", "hips"),
        ("LHipJoint", "left hips"),
        ("clavicle_l", "left shoulder"),
    ],
)
def test_canonical_names(name, key):
    assert retarget.canonical_name(name) == key


def test_same_skeleton_is_identity(source):
    out = retarget.retarget(source, source)
    np.testing.assert_allclose(kinematics.positions(out), kinematics.positions(source), atol=1e-9)


def test_hand_made_rig(source):
    rig = _game_rig()
    out = retarget.retarget(source, rig)
    assert out.joints == rig.joints and out.frame_time == source.frame_time
    assert out.num_frames == source.num_frames
    matches = retarget.match_joints(source, rig)
    assert {rig.joints[t].name: source.joints[s].name for t, s in matches.items()} == {
        "pelvis": "Hips",
        "spine_01": "Spine1",
        "spine_02": "Spine2",
        "neck": "Neck",
        "mixamorig:Head": "Head",
        "clavicle_l": "LeftShoulder",
        "L_UpperArm": "LeftArm",
        "lowerarm_l": "LeftForeArm",
        "hand_l": "LeftHand",
        "clavicle_r": "RightShoulder",
        "R_UpperArm": "RightArm",
        "lowerarm_r": "RightForeArm",
        "hand_r": "RightHand",
        "thigh_l": "LeftUpLeg",
        "calf_l": "LeftLeg",
        "foot_l": "LeftFoot",
        "thigh_r": "RightUpLeg",
        "calf_r": "RightLeg",
        "foot_r": "RightFoot",
    }
    _assert_follows(
        source,
        out,
        [(f"hand_{s}", f"{side}Hand") for s, side in (("l", "Left"), ("r", "Right"))]
        + [(f"lowerarm_{s}", f"{side}ForeArm") for s, side in (("l", "Left"), ("r", "Right"))]
        + [("mixamorig:Head", "Head")],
    )
    _assert_bones_and_rest(out, ["chest", "prop_l"])


def test_rest_poses_are_aligned(source):
    """The source's T-pose drives the A-pose rig into a T-pose: its upper arms turn to ±X."""
    rig = _game_rig()
    rest = source.with_values(np.zeros((1, source.num_channels)))
    pos = kinematics.positions(retarget.retarget(rest, rig))
    for arm, fore, sign in (("L_UpperArm", "lowerarm_l", 1.0), ("R_UpperArm", "lowerarm_r", -1.0)):
        bone = pos[0, rig.joint_index(fore)] - pos[0, rig.joint_index(arm)]
        np.testing.assert_allclose(bone / np.linalg.norm(bone), [sign, 0, 0], atol=1e-9)


@pytest.mark.parametrize(
    "file, unmatched, min_corr",
    [
        (
            "067_Speech_2_x_1_0.bvh",
            ["Neck1", "RightHandIndex4", "LeftForeArmEnd", "LeftToeBase"],
            0.95,
        ),
        # CMU has two spine joints for the source's four: the bend of the other two is lost
        ("cmu_example.bvh", ["LowerBack", "LHipJoint", "LThumb", "RightFingerBase"], 0.8),
    ],
)
def test_real_skeletons(source, real_data, file, unmatched, min_corr):
    target = bvh.read(real_data / file)
    out = retarget.retarget(source, target)
    assert out.joints == target.joints and out.num_frames == source.num_frames
    pairs = [(n, n) for n in ("LeftHand", "RightHand", "LeftForeArm", "RightForeArm", "Head")]
    _assert_follows(source, out, pairs, min_corr)
    _assert_bones_and_rest(out, unmatched)


def test_name_map_settles_unknown_names(source, tmp_path):
    rig = _game_rig()
    renamed = tuple(
        Joint("Bone_007", j.parent, j.offset, j.channels) if j.name == "hand_l" else j
        for j in rig.joints
    )
    rig = Clip(renamed, rig.frame_time, rig.values)
    assert "Bone_007" not in {rig.joints[t].name for t in retarget.match_joints(source, rig)}
    path = tmp_path / "map.json"
    path.write_text(json.dumps({"Bone_007": "LeftHand", "neck": None}))
    name_map = retarget.read_name_map(path)
    matches = retarget.match_joints(source, rig, name_map)
    names = {rig.joints[t].name: source.joints[s].name for t, s in matches.items()}
    assert names["Bone_007"] == "LeftHand" and "neck" not in names


def test_bad_name_maps_and_unmappable_skeletons(source, tmp_path):
    rig = _game_rig()
    with pytest.raises(ConfigError, match="target skeleton does not have: nothere"):
        retarget.match_joints(source, rig, {"nothere": "LeftHand"}, map_path="m.json")
    with pytest.raises(ConfigError, match="source skeleton does not have: LeftPaw"):
        retarget.match_joints(source, rig, {"hand_l": "LeftPaw"}, map_path="m.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"hand_l": ')
    with pytest.raises(ConfigError, match="not valid JSON"):
        retarget.read_name_map(bad)
    bad.write_text('["hand_l"]')
    with pytest.raises(ConfigError, match="JSON object"):
        retarget.read_name_map(bad)
    alien = Clip(
        (_j("Bone_001", -1, [0, 1, 0], ROT("ZXY")), _j("Bone_002", 0, [0, 5, 0], ROT("ZXY"))),
        0.05,
        np.zeros((1, 6)),
    )
    with pytest.raises(BvhError, match="no joint matches"):
        retarget.retarget(source, alien, target_path="alien.bvh")
