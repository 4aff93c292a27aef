"""Retargeting: chains matched by structure on rigs of ten conventions, names, name maps,
refusals, real skeletons."""

from __future__ import annotations

import json

import numpy as np
import pytest
import rigs

from gesture_jax import bvh, kinematics, retarget, synthetic
from gesture_jax.bvh import Clip, Joint
from gesture_jax.errors import BvhError, ConfigError

# The bound for every rig: arm bones within 3° of the source's (mean over frames), elbow
# angle within 3°, hand speed relative to the shoulder correlating at r >= 0.95.
MAX_DEG, MIN_R = 3.0, 0.95


@pytest.fixture(scope="module")
def source() -> Clip:
    """Four seconds of synthetic gesture motion on the 64-node training skeleton, 20 fps."""
    return synthetic.utterance(np.random.default_rng(7), 4.0, fps=20)[1]


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _hand_end(clip: Clip, pos: np.ndarray, hand: int, knuckle: str | None) -> np.ndarray:
    """Where the hand bone points: the middle finger's knuckle, else (a hand without fingers)
    the mean of the hand's children that lie away from it (its End Site)."""
    if knuckle is not None:
        return pos[:, clip.joint_index(knuckle)]
    kids = [k for k, j in enumerate(clip.joints) if j.parent == hand]
    kids = [k for k in kids if np.linalg.norm(clip.joints[k].offset) > 1e-9]
    return pos[:, kids].mean(axis=1)


def arm_measures(source: Clip, out: Clip, rig: rigs.Rig) -> dict[str, dict[str, float]]:
    """Per side: the mean angle (°) between each arm bone of ``out`` and the source's turned into
    the rig's world, the mean elbow-angle error (°), and the correlation of hand speed relative to
    the shoulder."""
    sp, tp = kinematics.positions(source), kinematics.positions(out)
    result = {}
    for side in ("left", "right"):
        names = [rig.landmarks[f"{side} {r}"] for r in ("upper arm", "forearm", "hand")]
        t = [out.joint_index(n) for n in names]
        s = [source.joint_index(side.title() + n) for n in ("Arm", "ForeArm", "Hand")]

        knuckle = rig.landmarks.get(f"{side} knuckle")

        def bones(clip, pos, i, knuckle):
            return [
                pos[:, i[1]] - pos[:, i[0]],
                pos[:, i[2]] - pos[:, i[1]],
                _hand_end(clip, pos, i[2], knuckle) - pos[:, i[2]],
            ]

        bt = bones(out, tp, t, knuckle)
        source_knuckle = side.title() + "HandMiddle1"
        bs = [b @ rig.world.T for b in bones(source, sp, s, source_knuckle)]
        speed_t = np.linalg.norm(np.diff(tp[:, t[2]] - tp[:, t[0]], axis=0), axis=-1)
        speed_s = np.linalg.norm(np.diff(sp[:, s[2]] - sp[:, s[0]], axis=0), axis=-1)
        result[side] = {
            "upper arm": float(_angle(bt[0], bs[0]).mean()),
            "forearm": float(_angle(bt[1], bs[1]).mean()),
            "hand": float(_angle(bt[2], bs[2]).mean()),
            "elbow": float(np.abs(_angle(bt[0], bt[1]) - _angle(bs[0], bs[1])).mean()),
            "r": float(np.corrcoef(speed_t, speed_s)[0, 1]),
        }
    return result


def _assert_rigid_with_followers_at_rest(out: Clip, report: dict):
    """Bones keep the target's lengths; joints the report says follow their parent have zero
    local rotation."""
    pos = kinematics.positions(out)
    lengths = np.linalg.norm(pos[:, 1:] - pos[:, out.parents[1:]], axis=-1)
    bones = np.linalg.norm(out.offsets[1:], axis=-1)
    np.testing.assert_allclose(
        lengths, np.broadcast_to(bones, lengths.shape), atol=1e-9 * bones.max()
    )
    for name, entry in report["joints"].items():
        if entry["source"] is None:
            j = out.joint_index(name)
            cols = [
                out.channel_starts[j] + k
                for k, c in enumerate(out.joints[j].channels)
                if c.endswith("rotation")
            ]
            np.testing.assert_allclose(out.values[:, cols], 0.0, atol=1e-9)


@pytest.mark.parametrize("make", rigs.CONVENTIONS, ids=lambda f: f.__name__)
def test_conventions(source, make):
    """Every convention's arms follow the source's within the issue's bounds, Z-up rigs in their
    own world; the report names each arm landmark's source joint."""
    rig = make()
    matching = retarget.match(source, rig.clip)
    out = matching.apply(source)
    assert out.joints == rig.clip.joints and out.num_frames == source.num_frames
    report = matching.report(source, out)
    up = rig.world @ [0.0, 1.0, 0.0]
    assert report["target_up"] == ("+" if up.sum() > 0 else "-") + "XYZ"[int(np.abs(up).argmax())]
    for side in ("left", "right"):
        chain = report["chains"][f"{side} arm"]
        for role, src in (("upper arm", "Arm"), ("forearm", "ForeArm"), ("hand", "Hand")):
            assert chain["target"][role] == rig.landmarks[f"{side} {role}"]
            assert report["joints"][rig.landmarks[f"{side} {role}"]]["source"] == (
                side.title() + src
            )
        m = arm_measures(source, out, rig)[side]
        assert max(m["upper arm"], m["forearm"], m["hand"]) <= MAX_DEG, (side, m)
        assert m["elbow"] <= MAX_DEG and m["r"] >= MIN_R, (side, m)
    _assert_rigid_with_followers_at_rest(out, report)


def test_one_chest_gets_the_composed_spine_and_a_long_spine_shares_it(source):
    """A target with one spine bone (Hips → Chest) and one with six: the chest turns exactly as
    the source's Spine3 (the composition of its four spine joints); the six share the bend out,
    none turning more against its parent than the source's most-turned spine joint."""
    names = rigs.biovision().clip.joint_names
    assert "Chest" in names
    src_glob = kinematics.global_rotations(source)
    for segments in (1, 6):
        rig = rigs.build(
            f"spine{segments}",
            {
                **rigs._sided(
                    {
                        "collar": "{side}Collar",
                        "upper": "{side}UpArm",
                        "fore": "{side}LowArm",
                        "hand": "{side}Hand",
                    },
                    rigs.SIDE["Left"],
                ),
                "hips": "Hips",
                "chest": "Chest",
            },
            spine=segments,
        )
        out = retarget.match(source, rig.clip).apply(source)
        glob = kinematics.global_rotations(out)
        chest = out.joint_index("Chest")
        # from the first frame on, the chest turns (in the world) as Spine3 does
        rel_t = glob[:, chest] @ np.swapaxes(glob[:1, chest], -1, -2)
        s3 = source.joint_index("Spine3")
        rel_s = src_glob[:, s3] @ np.swapaxes(src_glob[:1, s3], -1, -2)
        np.testing.assert_allclose(rel_t, rel_s, atol=1e-6)
        if segments == 6:  # Hips, five Bone_ joints, Chest
            spine_t = [0] + [k for k, n in enumerate(out.joint_names) if n.startswith("Bone_")][:5]
            spine_t.append(chest)
            assert [out.parents[k] for k in spine_t[1:]] == spine_t[:-1]
            names = ("Hips", "Spine", "Spine1", "Spine2", "Spine3")
            spine_s = [source.joint_index(n) for n in names]
            steps_t = _motion_steps(glob, spine_t)
            steps_s = _motion_steps(src_glob, spine_s)
            assert steps_t.shape[1] == 6 and np.all(steps_t.max(axis=0) > 0)
            assert steps_t.max() <= steps_s.max() + 1e-6


def _motion_steps(glob: np.ndarray, chain: list[int]) -> np.ndarray:
    """Per frame, the angle (°) between consecutive joints' turns since the first frame (in the
    world): how the chain's bend is shared out along it."""
    turn = glob[:, chain] @ np.swapaxes(glob[:1, chain], -1, -2)
    rel = turn[:, 1:] @ np.swapaxes(turn[:, :-1], -1, -2)
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def test_rest_poses_are_aligned(source):
    """The source's T-pose drives an A-pose rig into a T-pose: its upper arms turn to ±X."""
    rig = rigs.unity()
    rest = source.with_values(np.zeros((1, source.num_channels)))
    pos = kinematics.positions(retarget.retarget(rest, rig.clip))
    for side, sign in (("left", 1.0), ("right", -1.0)):
        arm = rig.clip.joint_index(rig.landmarks[f"{side} upper arm"])
        fore = rig.clip.joint_index(rig.landmarks[f"{side} forearm"])
        bone = pos[0, fore] - pos[0, arm]
        np.testing.assert_allclose(bone / np.linalg.norm(bone), [sign, 0, 0], atol=1e-9)


def test_up_flag_overrides_detection(source):
    """``up`` gives the target's up axis: a Z-up rig told it is Y-up stands on its back (its
    head moves off +Z), told Z-up matches what detection found."""
    rig = rigs.rigify()
    found = retarget.match(source, rig.clip)
    told = retarget.match(source, rig.clip, up="+z")
    np.testing.assert_allclose(told.world, found.world)
    wrong = retarget.match(source, rig.clip, up="y")
    assert not np.allclose(wrong.world, found.world)
    with pytest.raises(ConfigError, match="--up"):
        retarget.parse_up("sideways")


def _sideless(arms: int = 3) -> Clip:
    """A rig whose limbs have no side in their names and whose feet point straight down (nothing
    says which side is left); with ``arms`` < 3 the first arm is too short to hold a forearm."""
    names = {"hips": "Root", "chest": "Torso", "neck1": "Neck", "head": "Head"}
    for side, letter in (("L", "A"), ("R", "B")):
        names.update(
            {
                f"{side}_collar": f"Clav{letter}",
                f"{side}_upper": f"Arm{letter}",
                f"{side}_fore": f"Fore{letter}",
                f"{side}_hand": f"Paw{letter}",
                f"{side}_thigh": f"Thigh{letter}",
                f"{side}_shin": f"Shin{letter}",
                f"{side}_foot": f"Hoof{letter}",
            }
        )
    rig = rigs.build("sideless", names, spine=1).clip
    drop = rig.joint_index("PawA") if arms < 3 else None  # its End Site then ends ForeA
    keep = [k for k in range(len(rig.joints)) if k != drop]
    joints = []
    for k in keep:
        j = rig.joints[k]
        offset, parent = j.offset, j.parent
        if j.is_end_site and rig.joints[parent].name.startswith("Hoof"):
            offset = np.array([0.0, -8.0, 0.0])  # the feet point down
        if drop is not None and parent == drop:
            parent, offset = rig.joints[drop].parent, offset + rig.joints[drop].offset
        joints.append(
            Joint(
                j.name, -1 if parent < 0 else keep.index(parent), offset, j.channels, j.is_end_site
            )
        )
    return Clip(tuple(joints), rig.frame_time, np.zeros((1, sum(len(j.channels) for j in joints))))


def test_unmatchable_arms_are_refused_with_a_fix(source, tmp_path):
    """No side in the names and feet pointing down: one line naming the arms and a name-map
    entry; that entry settles it."""
    rig = _sideless()
    with pytest.raises(BvhError) as err:
        retarget.match(source, rig, target_path="sideless.bvh")
    line = str(err.value)
    assert "\n" not in line and line.startswith("sideless.bvh: cannot tell the left arm")
    assert "ClavA" in line and "ClavB" in line
    entry = json.loads(line[line.index("{") :])
    matching = retarget.match(source, rig, entry)
    report = matching.report(source)
    assert report["joints"][next(iter(entry))]["source"] == entry[next(iter(entry))]
    out = matching.apply(source)
    assert not np.allclose(out.values[:, 3:], 0.0)


def test_an_arm_too_short_is_refused(source, tmp_path):
    path = tmp_path / "short.bvh"
    bvh.write(_sideless(arms=2), path)
    with pytest.raises(BvhError, match="cannot be matched: its joints ClavA, ArmA, ForeA") as err:
        retarget.match(source, bvh.read(path), target_path=path)
    assert "\n" not in str(err.value)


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
        ("DEF-upper_arm.L.001", "left arm 1"),
        ("J_Bip_L_UpperArm", "left arm"),
        ("J_Bip_C_Hips", "hips"),
        ("calf_r", "right leg"),
        ("pelvis", "hips"),
        ("LHipJoint", "left hips"),
        ("clavicle_l", "left shoulder"),
        ("SHOULDER_LEFT", "left shoulder"),
    ],
)
def test_canonical_names(name, key):
    assert retarget.canonical_name(name) == key


def test_same_skeleton_is_identity(source):
    out = retarget.retarget(source, source)
    np.testing.assert_allclose(kinematics.positions(out), kinematics.positions(source), atol=1e-9)


def test_name_map_pins_and_releases_joints(source, tmp_path):
    rig = rigs.mixamo().clip
    path = tmp_path / "map.json"
    path.write_text(
        json.dumps({"mixamorig:Neck": None, "mixamorig:LeftHandIndex1": "LeftHandRing1"})
    )
    matching = retarget.match(source, rig, retarget.read_name_map(path))
    joints = matching.report(source)["joints"]
    assert joints["mixamorig:Neck"]["source"] is None
    assert joints["mixamorig:LeftHandIndex1"]["source"] == "LeftHandRing1"
    assert joints["mixamorig:LeftArm"]["source"] == "LeftArm"


def test_bad_name_maps(source, tmp_path):
    rig = rigs.mixamo().clip
    with pytest.raises(ConfigError, match="target skeleton does not have: nothere"):
        retarget.match(source, rig, {"nothere": "LeftHand"}, map_path="m.json")
    with pytest.raises(ConfigError, match="source skeleton does not have: LeftPaw"):
        retarget.match(source, rig, {"mixamorig:LeftHand": "LeftPaw"}, map_path="m.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"hand_l": ')
    with pytest.raises(ConfigError, match="not valid JSON"):
        retarget.read_name_map(bad)
    bad.write_text('["hand_l"]')
    with pytest.raises(ConfigError, match="JSON object"):
        retarget.read_name_map(bad)
    alien = Clip(
        (
            Joint("Bone_001", -1, np.array([0.0, 1, 0]), ("Zrotation",), False),
            Joint("Bone_001_End", 0, np.array([0.0, 5, 0]), (), True),
        ),
        0.05,
        np.zeros((1, 1)),
    )
    with pytest.raises(BvhError, match="alien.bvh: has 1 end points"):
        retarget.retarget(source, alien, target_path="alien.bvh")


@pytest.mark.parametrize("file", ["067_Speech_2_x_1_0.bvh", "cmu_example.bvh"])
def test_real_skeletons(source, real_data, file):
    target = bvh.read(real_data / file)
    matching = retarget.match(source, target)
    out = matching.apply(source)
    report = matching.report(source, out)
    assert out.joints == target.joints and out.num_frames == source.num_frames
    for side in ("left", "right"):
        chain = report["chains"][f"{side} arm"]["target"]
        side_name = side.title()
        assert (chain["upper arm"], chain["forearm"], chain["hand"]) == (
            f"{side_name}Arm",
            f"{side_name}ForeArm",
            f"{side_name}Hand",
        )
        bones = report["chains"][f"{side} arm"]["bones_deg"]
        assert bones["upper arm → forearm"] < 1e-3 and bones["forearm → hand"] < 1e-3
    _assert_rigid_with_followers_at_rest(out, report)


def test_generate_reports_refuses_and_takes_the_fix(rel_trained, tmp_path, capfd):
    """``generate --skeleton``: an arm it cannot place is one error line (exit 2, nothing
    written) whose name-map entry then works; the report is printed and written beside the
    output; ``--up`` is taken."""
    from faults import write_audio
    from helpers import assert_error_line, run_cli

    workdir, _ = rel_trained
    argv = ["generate", "--workdir", workdir, "--audio", write_audio("clip_0_1s", tmp_path)]
    argv.append("--no-video")
    sideless = tmp_path / "sideless.bvh"
    bvh.write(_sideless(), sideless)
    rc, _, err = run_cli(capfd, *argv, "--out", tmp_path / "a" / "g", "--skeleton", sideless)
    line = assert_error_line(rc, err, str(sideless), "cannot tell the left arm", "--name-map")
    assert not (tmp_path / "a").exists()
    (tmp_path / "map.json").write_text(line[line.index("{") :])
    fixed = ["--skeleton", sideless, "--name-map", tmp_path / "map.json"]
    rc, out, err = run_cli(capfd, *argv, "--out", tmp_path / "b" / "g", *fixed)
    assert rc == 0, err
    report = json.loads((tmp_path / "b" / "g.retarget.json").read_text())
    assert report["joints"]["ArmA"] == {"source": "LeftArm", "how": "name map"}
    assert report["chains"]["left arm"]["target"]["forearm"] == "ForeA"
    assert "left arm: Torso←Spine3, ClavA←LeftShoulder, ArmA←LeftArm, ForeA←LeftForeArm" in out
    rigify = tmp_path / "rigify.bvh"
    bvh.write(rigs.rigify().clip, rigify)
    rc, out, err = run_cli(
        capfd, *argv, "--out", tmp_path / "c" / "g", "--skeleton", rigify, "--up=-y"
    )
    assert rc == 0 and "retargeting: target up -Y (source +Y)" in out, err
    rc, _, err = run_cli(capfd, *argv, "--out", tmp_path / "d" / "g", "--up", "z")
    assert_error_line(rc, err, "--up", "only applies with --skeleton")


def test_the_measures_catch_a_limb_held_at_rest(source):
    """The bounds can fail: the Biovision rig with its left forearm released by a name map
    (following the upper arm, straight at the elbow) breaks them on that side only."""
    rig = rigs.biovision()
    out = retarget.match(source, rig.clip, {"LeftLowArm": None}).apply(source)
    m = arm_measures(source, out, rig)
    assert m["left"]["forearm"] > MAX_DEG and m["left"]["elbow"] > MAX_DEG
    assert m["right"]["forearm"] <= MAX_DEG
