"""Target rigs of common conventions, generated in code (no third-party files): each is one body
(a chosen rest pose, up axis, segment counts and bone lengths) named the convention's way."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gesture_jax.bvh import Clip, Joint

POS = ("Xposition", "Yposition", "Zposition")
FINGERS = ("Thumb", "Index", "Middle", "Ring", "Pinky")
# finger bases and bone lengths (cm) from the wrist of a left hand along +X, as the training
# skeleton's
_FINGER_BASE = {
    "Thumb": (2.5, -1.0, 2.5),
    "Index": (9.5, 0.0, 2.2),
    "Middle": (9.5, 0.0, 0.3),
    "Ring": (9.0, 0.0, -1.7),
    "Pinky": (8.3, 0.0, -3.6),
}
_FINGER_BONES = (4.0, 2.5, 2.0)


@dataclass(frozen=True)
class Rig:
    """A generated rig: its clip (one rest frame), where its landmarks are (by name: "left upper
    arm", "left forearm", "left hand", …) and the turn from the source's world (Y up, +Z
    forward, +X left) to the rig's."""

    name: str
    clip: Clip
    landmarks: dict[str, str]
    world: np.ndarray


def _turn(up: str) -> np.ndarray:
    """Source world (Y up, +Z forward) → the rig's: ``"y"``; ``"z"`` (Blender, Max: +Z up, facing
    −Y); ``"z+x"`` (+Z up, facing +X, left +Y)."""
    if up == "y":
        return np.eye(3)
    if up == "z":
        return np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    if up == "z+x":
        return np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]])
    raise ValueError(up)


def _rot_z(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _rot_y(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def build(
    name: str,
    names: dict[str, str],
    *,
    pose: str = "T",
    up: str = "y",
    units: float = 1.0,
    spine: int = 3,
    neck: int = 1,
    collar: str = "yes",
    fingers: bool = False,
    toes: bool = False,
    hip_joint: bool = False,
    split: bool = False,
    twist: bool = False,
    root: bool = False,
    arm: tuple[float, float, float] = (29.0, 25.0, 18.0),
    leg: tuple[float, float] = (45.0, 43.0),
    elbow_bend: float = 0.0,
    orders: tuple[str, ...] = ("ZXY",),
    palm: float | None = None,
    thighs_on: str = "hips",
    arms_on: str = "chest",
) -> Rig:
    """One rig. ``names`` maps body keys (``hips``, ``spine1``…, ``chest``, ``neck1``…, ``head``,
    ``L_collar``, ``L_upper``, ``L_fore``, ``L_hand``, ``L_thigh``, ``L_shin``, ``L_foot``,
    ``L_toe``, ``L_hip``, ``L_upper2`` …, fingers ``L_Index1`` …, ``root``) to joint names;
    ``pose`` "T" or "A" (arms 45° down); ``collar`` "yes", "no" or "zero" (at the chest);
    ``split`` halves the upper arm, forearm, thigh and shin (Rigify); ``twist`` adds twist
    bones beside them (Unreal); ``thighs_on`` "hips" or "spine1" (3ds Max Biped);
    ``arms_on`` "chest" or "neck1" (Biped's clavicles hang off the neck)."""
    nodes: list[tuple[str, str | None, np.ndarray]] = []  # key, parent key, position (T-pose)

    def add(key, parent, pos):
        nodes.append((key, parent, np.asarray(pos, dtype=float)))
        return key

    hips = np.array([0.0, 100.0, 0.0])
    chest_pos = np.array([0.0, 145.0, -1.0])
    top = add("root", None, [0, 0, 0]) if root else None
    add("hips", top, hips)
    parent = "hips"
    for i in range(1, spine):
        f = i / spine
        add(f"spine{i}", parent, hips + f * (chest_pos - hips) + [0, 0, 2.0 * np.sin(np.pi * f)])
        parent = f"spine{i}"
    add("chest", parent, chest_pos)
    head = np.array([0.0, 165.0, 1.0])
    parent = "chest"
    for i in range(1, neck + 1):
        add(f"neck{i}", parent, chest_pos + (i / (neck + 1)) * (head - chest_pos) * 1.4)
        parent = f"neck{i}"
    if arms_on == "neck1":  # Biped: the neck joint at the base of the neck, clavicles off it
        nodes[-1] = ("neck1", nodes[-1][1], np.array([0.0, 150.0, -0.5]))
    add("head", parent, head if neck == 0 else nodes[-1][2] + [0, 7, 0.5])
    add("head_end", "head", nodes[-1][2] + [0, 16, 0])
    for side, m in (("L", 1.0), ("R", -1.0)):
        mirror = np.array([m, 1.0, 1.0])
        shoulder = np.array([17.0, 152.0, 0.0]) * mirror
        turn = _rot_z(-45.0 * m) if pose == "A" else np.eye(3)
        bend = _rot_y(elbow_bend * m)
        elbow = shoulder + turn @ (np.array([arm[0], 0, 0]) * mirror)
        wrist = elbow + turn @ bend @ (np.array([arm[1], 0, 0]) * mirror)
        frame = turn @ bend @ np.diag(mirror)

        def hand(v, wrist=wrist, frame=frame):
            return wrist + frame @ np.asarray(v, dtype=float)

        base = {"chest": "chest", "neck1": "neck1"}[arms_on]
        if collar == "yes":
            parent = add(f"{side}_collar", base, np.array([3.0, 151.0, 0.0]) * mirror)
        elif collar == "zero":
            parent = add(f"{side}_collar", base, chest_pos)
        else:
            parent = base
        parent = add(f"{side}_upper", parent, shoulder)
        if split:
            parent = add(f"{side}_upper2", parent, (shoulder + elbow) / 2)
        if twist:
            add(f"{side}_uptwist", f"{side}_upper", (shoulder + elbow) / 2)
            add(f"{side}_uptwist_end", f"{side}_uptwist", (shoulder + 3 * elbow) / 4)
        parent = add(f"{side}_fore", parent, elbow)
        if split:
            parent = add(f"{side}_fore2", parent, (elbow + wrist) / 2)
        if twist:
            add(f"{side}_lotwist", f"{side}_fore", (elbow + wrist) / 2)
            add(f"{side}_lotwist_end", f"{side}_lotwist", (elbow + 3 * wrist) / 4)
        add(f"{side}_hand", parent, wrist)
        if fingers:
            for finger in FINGERS:
                p, pos = f"{side}_hand", np.array(_FINGER_BASE[finger])
                direction = pos / np.linalg.norm(pos) if finger == "Thumb" else np.array([1, 0, 0])
                for k in range(1, 4):
                    p = add(f"{side}_{finger}{k}", p, hand(pos))
                    pos = pos + _FINGER_BONES[k - 1] * direction
                add(f"{side}_{finger}_end", p, hand(pos))
        else:
            p = f"{side}_hand"
            if palm is not None:  # SMPL: a "hand" joint past the wrist
                p = add(f"{side}_palm", p, hand([palm, 0, 0]))
            add(f"{side}_hand_end", p, hand([arm[2], 0, 0]))
        upleg = np.array([9.0, 95.0, 0.0]) * mirror
        knee = upleg + [0, -leg[0], 0]
        ankle = knee + [0, -leg[1], 0]
        parent = {"hips": "hips", "spine1": "spine1"}[thighs_on]
        if hip_joint:
            parent = add(f"{side}_hip", parent, hips)
        parent = add(f"{side}_thigh", parent, upleg)
        if split:
            parent = add(f"{side}_thigh2", parent, (upleg + knee) / 2)
        parent = add(f"{side}_shin", parent, knee)
        if split:
            parent = add(f"{side}_shin2", parent, (knee + ankle) / 2)
        add(f"{side}_foot", parent, ankle)
        if toes:
            add(f"{side}_toe", f"{side}_foot", ankle + [0, -6, 13])
            add(f"{side}_toe_end", f"{side}_toe", ankle + [0, -6, 19])
        else:
            add(f"{side}_foot_end", f"{side}_foot", ankle + [0, -7, 15])
    world = _turn(up)
    kids: dict[str | None, list] = {}
    for node in nodes:
        kids.setdefault(node[1], []).append(node)
    ordered, stack = [], list(reversed(kids[None]))
    while stack:  # depth-first, as a BVH file lists them
        node = stack.pop()
        ordered.append(node)
        stack.extend(reversed(kids.get(node[0], [])))
    nodes = ordered
    index = {key: i for i, (key, _, _) in enumerate(nodes)}
    has_children = {p for _, p, _ in nodes if p is not None}
    joints = []
    for i, (key, parent, pos) in enumerate(nodes):
        offset = units * world @ (pos - (nodes[index[parent]][2] if parent else 0.0))
        end = key not in has_children and key.endswith("end")
        order = orders[i % len(orders)]
        channels = (
            () if end else ((POS if parent is None else ()) + tuple(f"{a}rotation" for a in order))
        )
        label = names.get(key, key if end else f"Bone_{i:03d}")
        if end:
            label = f"{names.get(key.rsplit('_', 1)[0], key)}_End"
        joints.append(Joint(label, -1 if parent is None else index[parent], offset, channels, end))
    clip = Clip(tuple(joints), 1 / 30, np.zeros((1, sum(len(j.channels) for j in joints))))
    landmarks = {}
    for side, word in (("L", "left"), ("R", "right")):
        landmarks[f"{word} upper arm"] = names[f"{side}_upper"]
        landmarks[f"{word} forearm"] = names[f"{side}_fore"]
        landmarks[f"{word} hand"] = names[f"{side}_hand"]
        if fingers:  # the hand bone points to the middle finger's knuckle
            landmarks[f"{word} knuckle"] = names.get(f"{side}_Middle1", f"{side}_Middle1")
    return Rig(name, clip, landmarks, world)


def _sided(table: dict[str, str], fmt) -> dict[str, str]:
    """``table`` key → name with ``{s}`` / ``{side}`` filled for both sides by ``fmt(side)``."""
    out = {}
    for key, value in table.items():
        if "{" in value:
            for side in ("L", "R"):
                out[f"{side}_{key}"] = value.format(**fmt(side))
        else:
            out[key] = value
    return out


def _fingers(fmt: str, first: int = 1) -> dict[str, str]:
    return {
        f"{f}{k}": fmt.format(f=f, k=k + first - 1, fl=f.lower())
        for f in FINGERS
        for k in (1, 2, 3)
    }


SIDE = {
    "Left": lambda s: {"side": "Left" if s == "L" else "Right"},
    "l": lambda s: {"s": s.lower()},
    "L": lambda s: {"s": s},
    "left": lambda s: {"side": "left" if s == "L" else "right"},
}


def biovision() -> Rig:
    names = _sided(
        {
            "hips": "Hips",
            "chest": "Chest",
            "neck1": "Neck",
            "head": "Head",
            "collar": "{side}Collar",
            "upper": "{side}UpArm",
            "fore": "{side}LowArm",
            "hand": "{side}Hand",
            "thigh": "{side}UpLeg",
            "shin": "{side}LowLeg",
            "foot": "{side}Foot",
        },
        SIDE["Left"],
    )
    return build("biovision", names, spine=1, orders=("ZXY",))


def collar_shoulder_elbow_wrist() -> Rig:
    names = _sided(
        {
            "hips": "Hips",
            "spine1": "Spine",
            "chest": "Chest",
            "neck1": "Neck",
            "head": "Head",
            "collar": "{side}Collar",
            "upper": "{side}Shoulder",
            "fore": "{side}Elbow",
            "hand": "{side}Wrist",
            "thigh": "{side}Hip",
            "shin": "{side}Knee",
            "foot": "{side}Ankle",
        },
        SIDE["Left"],
    )
    return build("collar-shoulder-elbow-wrist", names, spine=2, pose="A", arm=(30.0, 26.0, 16.0))


def cmu() -> Rig:
    names = _sided(
        {
            "hips": "Hips",
            "spine1": "LowerBack",
            "spine2": "Spine",
            "chest": "Spine1",
            "neck1": "Neck",
            "neck2": "Neck1",
            "head": "Head",
            "collar": "{side}Shoulder",
            "upper": "{side}Arm",
            "fore": "{side}ForeArm",
            "hand": "{side}Hand",
            "hip": "{side}HipJoint",
            "thigh": "{side}UpLeg",
            "shin": "{side}Leg",
            "foot": "{side}Foot",
            "toe": "{side}ToeBase",
        },
        SIDE["Left"],
    )
    names.update({"L_hip": "LHipJoint", "R_hip": "RHipJoint"})
    return build(
        "cmu",
        names,
        spine=3,
        neck=2,
        collar="zero",
        hip_joint=True,
        toes=True,
        units=0.4,
        orders=("ZYX",),
    )


def mixamo() -> Rig:
    names = _sided(
        {
            "hips": "mixamorig:Hips",
            "spine1": "mixamorig:Spine",
            "spine2": "mixamorig:Spine1",
            "chest": "mixamorig:Spine2",
            "neck1": "mixamorig:Neck",
            "head": "mixamorig:Head",
            "collar": "mixamorig:{side}Shoulder",
            "upper": "mixamorig:{side}Arm",
            "fore": "mixamorig:{side}ForeArm",
            "hand": "mixamorig:{side}Hand",
            "thigh": "mixamorig:{side}UpLeg",
            "shin": "mixamorig:{side}Leg",
            "foot": "mixamorig:{side}Foot",
            "toe": "mixamorig:{side}ToeBase",
        },
        SIDE["Left"],
    )
    for side, word in (("L", "Left"), ("R", "Right")):
        for key, value in _fingers("mixamorig:" + word + "Hand{f}{k}").items():
            names[f"{side}_{key}"] = value
    return build("mixamo", names, spine=3, fingers=True, toes=True, orders=("ZXY", "XYZ"))


def unity() -> Rig:
    names = _sided(
        {
            "hips": "Hips",
            "spine1": "Spine",
            "spine2": "Chest",
            "chest": "UpperChest",
            "neck1": "Neck",
            "head": "Head",
            "collar": "{side}Shoulder",
            "upper": "{side}UpperArm",
            "fore": "{side}LowerArm",
            "hand": "{side}Hand",
            "thigh": "{side}UpperLeg",
            "shin": "{side}LowerLeg",
            "foot": "{side}Foot",
            "toe": "{side}Toes",
        },
        SIDE["Left"],
    )
    return build("unity", names, spine=3, pose="A", toes=True, arm=(27.0, 26.0, 18.0))


def unreal() -> Rig:
    names = _sided(
        {
            "root": "root",
            "hips": "pelvis",
            "spine1": "spine_01",
            "spine2": "spine_02",
            "chest": "spine_03",
            "neck1": "neck_01",
            "head": "head",
            "collar": "clavicle_{s}",
            "upper": "upperarm_{s}",
            "uptwist": "upperarm_twist_01_{s}",
            "fore": "lowerarm_{s}",
            "lotwist": "lowerarm_twist_01_{s}",
            "hand": "hand_{s}",
            "thigh": "thigh_{s}",
            "shin": "calf_{s}",
            "foot": "foot_{s}",
            "toe": "ball_{s}",
        },
        SIDE["l"],
    )
    for side in ("L", "R"):
        for key, value in _fingers("{fl}_0{k}_" + side.lower()).items():
            names[f"{side}_{key}"] = value
    return build(
        "unreal",
        names,
        root=True,
        spine=3,
        pose="A",
        up="z+x",
        twist=True,
        fingers=True,
        toes=True,
        orders=("XYZ", "ZXY"),
    )


def vrm() -> Rig:
    names = _sided(
        {
            "root": "Root",
            "hips": "J_Bip_C_Hips",
            "spine1": "J_Bip_C_Spine",
            "spine2": "J_Bip_C_Chest",
            "chest": "J_Bip_C_UpperChest",
            "neck1": "J_Bip_C_Neck",
            "head": "J_Bip_C_Head",
            "collar": "J_Bip_{s}_Shoulder",
            "upper": "J_Bip_{s}_UpperArm",
            "fore": "J_Bip_{s}_LowerArm",
            "hand": "J_Bip_{s}_Hand",
            "thigh": "J_Bip_{s}_UpperLeg",
            "shin": "J_Bip_{s}_LowerLeg",
            "foot": "J_Bip_{s}_Foot",
            "toe": "J_Bip_{s}_ToeBase",
        },
        SIDE["L"],
    )
    for side in ("L", "R"):
        for key, value in _fingers("J_Bip_" + side + "_{f}{k}").items():
            names[f"{side}_{key}"] = value
    return build(
        "vrm",
        names,
        root=True,
        spine=3,
        fingers=True,
        toes=True,
        units=0.01,
        arm=(24.0, 22.0, 16.0),
        leg=(40.0, 38.0),
    )


def rigify() -> Rig:
    names = _sided(
        {
            "hips": "DEF-spine",
            "spine1": "DEF-spine.001",
            "spine2": "DEF-spine.002",
            "chest": "DEF-spine.003",
            "neck1": "DEF-spine.004",
            "neck2": "DEF-spine.005",
            "head": "DEF-spine.006",
            "collar": "DEF-shoulder.{s}",
            "upper": "DEF-upper_arm.{s}",
            "upper2": "DEF-upper_arm.{s}.001",
            "fore": "DEF-forearm.{s}",
            "fore2": "DEF-forearm.{s}.001",
            "hand": "DEF-hand.{s}",
            "thigh": "DEF-thigh.{s}",
            "thigh2": "DEF-thigh.{s}.001",
            "shin": "DEF-shin.{s}",
            "shin2": "DEF-shin.{s}.001",
            "foot": "DEF-foot.{s}",
            "toe": "DEF-toe.{s}",
        },
        SIDE["L"],
    )
    return build(
        "rigify",
        names,
        spine=3,
        neck=2,
        pose="A",
        up="z",
        split=True,
        toes=True,
        elbow_bend=8.0,
        orders=("XYZ",),
    )


def biped() -> Rig:
    names = _sided(
        {
            "root": "Bip01",
            "hips": "Bip01 Pelvis",
            "spine1": "Bip01 Spine",
            "spine2": "Bip01 Spine1",
            "chest": "Bip01 Spine2",
            "neck1": "Bip01 Neck",
            "head": "Bip01 Head",
            "collar": "Bip01 {s} Clavicle",
            "upper": "Bip01 {s} UpperArm",
            "fore": "Bip01 {s} Forearm",
            "hand": "Bip01 {s} Hand",
            "thigh": "Bip01 {s} Thigh",
            "shin": "Bip01 {s} Calf",
            "foot": "Bip01 {s} Foot",
            "toe": "Bip01 {s} Toe0",
        },
        SIDE["L"],
    )
    for side in ("L", "R"):
        for i, f in enumerate(FINGERS):
            for k in (1, 2, 3):
                suffix = "" if k == 1 else str(k - 1)
                names[f"{side}_{f}{k}"] = f"Bip01 {side} Finger{i}{suffix}"
    return build(
        "3ds max biped",
        names,
        root=True,
        spine=3,
        up="z",
        fingers=True,
        toes=True,
        thighs_on="spine1",
        arms_on="neck1",
        units=1 / 2.54,
        orders=("YZX", "ZXY"),
    )


def smpl() -> Rig:
    names = _sided(
        {
            "hips": "pelvis",
            "spine1": "spine1",
            "spine2": "spine2",
            "chest": "spine3",
            "neck1": "neck",
            "head": "head",
            "collar": "{side}_collar",
            "upper": "{side}_shoulder",
            "fore": "{side}_elbow",
            "hand": "{side}_wrist",
            "palm": "{side}_hand",
            "thigh": "{side}_hip",
            "shin": "{side}_knee",
            "foot": "{side}_ankle",
            "toe": "{side}_foot",
        },
        SIDE["left"],
    )
    return build(
        "smpl",
        names,
        spine=3,
        toes=True,
        units=0.01,
        arm=(26.0, 25.0, 12.0),
        palm=8.0,
        orders=("XYZ",),
    )


CONVENTIONS = (
    biovision,
    collar_shoulder_elbow_wrist,
    cmu,
    mixamo,
    unity,
    unreal,
    vrm,
    rigify,
    biped,
    smpl,
)
