"""What a joint's name says, for retargeting: canonical keys, sides and limb roles (hints the
structural matcher in :mod:`gesture_jax.retarget_body` uses where the geometry leaves a choice), the
user's JSON name map and ``--up`` axis.

Kept apart from the matcher because these rules are about naming conventions of rigs (Mixamo,
Unity, SMPL, Biped …), not about skeleton structure.
"""

from __future__ import annotations

import json
import os
import re

import numpy as np

from gesture_jax.errors import ConfigError

_PREFIX = re.compile(
    r"^(mixamorig\d*|bip\d*|def|character\d*|j_bip|j_sec|j_adj)(?=[\s_\-.:]|[A-Z]|$)[\s_\-.:]*",
    re.I,
)
_TOKEN = re.compile(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|\d+")
_SIDES = {"l": "left", "left": "left", "r": "right", "right": "right"}
_FILLER = {"joint", "jnt", "bone", "bn", "c"}
_FINGERS = {"thumb", "index", "middle", "ring", "pinky", "little", "pinkie"}
_SYNONYMS = {
    "upperarm": "arm",
    "uparm": "arm",
    "lowerarm": "forearm",
    "lowarm": "forearm",
    "wrist": "hand",
    "clavicle": "shoulder",
    "collar": "shoulder",
    "thigh": "upleg",
    "upperleg": "upleg",
    "calf": "leg",
    "lowerleg": "leg",
    "lowleg": "leg",
    "shin": "leg",
    "ankle": "foot",
    "toebase": "toe",
    "toes": "toe",
    "ball": "toe",
    "pelvis": "hips",
    "hip": "hips",
    "little": "pinky",
    "pinkie": "pinky",
}
# What a joint's name says it is along a limb (a hint; "shoulder" is the collar in Mixamo and
# Unity, the upper arm in SMPL and Collar/Shoulder/Elbow/Wrist rigs).
_ROLE_WORDS = {
    "clavicle": {"collar"},
    "collar": {"collar"},
    "collarbone": {"collar"},
    "shoulder": {"collar", "upper arm"},
    "arm": {"upper arm"},
    "upperarm": {"upper arm"},
    "uparm": {"upper arm"},
    "humerus": {"upper arm"},
    "forearm": {"forearm"},
    "lowerarm": {"forearm"},
    "lowarm": {"forearm"},
    "elbow": {"forearm"},
    "hand": {"hand"},
    "wrist": {"hand"},
    "hip": {"hip", "upper leg"},
    "upleg": {"upper leg"},
    "thigh": {"upper leg"},
    "upperleg": {"upper leg"},
    "leg": {"lower leg"},
    "lowleg": {"lower leg"},
    "lowerleg": {"lower leg"},
    "calf": {"lower leg"},
    "shin": {"lower leg"},
    "knee": {"lower leg"},
    "foot": {"foot"},
    "ankle": {"foot"},
}


_AXES = {"x": 0, "y": 1, "z": 2}


def name_parts(name: str) -> tuple[str, list[str]]:
    """A joint name's side (``"left"``, ``"right"`` or ``""``) and its other lower-case tokens."""
    base = re.split(r"[:|]", name)[-1]
    base = _PREFIX.sub("", base)
    tokens = [t.lower() for t in _TOKEN.findall(base)]
    tokens = [t for t in tokens if t not in _FILLER]
    side = ""
    words = [t for t in tokens if not t.isdigit()]
    if words and words[0] in _SIDES:
        side = _SIDES[words[0]]
        tokens.remove(words[0])
    elif words and words[-1] in _SIDES:
        side = _SIDES[words[-1]]
        del tokens[len(tokens) - 1 - tokens[::-1].index(words[-1])]
    return side, tokens


def canonical_name(name: str) -> str:
    """The key two joint names are matched by: ``"mixamorig:LeftArm"``, ``"L_UpperArm"`` and
    ``"upperarm_l"`` all give ``"left arm"``; ``"Spine_01"`` and ``"Spine1"`` give ``"spine 1"``."""
    side, tokens = name_parts(name)
    if any(t in _FINGERS for t in tokens):
        tokens = [t for t in tokens if t != "hand"]
    word = "".join(t for t in tokens if not t.isdigit())
    word = _SYNONYMS.get(word, word)
    number = "".join(str(int(t)) for t in tokens if t.isdigit())
    return " ".join(part for part in (side, word, number) if part)


def name_roles(name: str) -> set[str]:
    _, tokens = name_parts(name)
    if any(t in _FINGERS for t in tokens):
        return {"finger"}
    return _ROLE_WORDS.get("".join(t for t in tokens if not t.isdigit()), set())


def read_name_map(path: str | os.PathLike) -> dict[str, str | None]:
    """A JSON object ``{"<target joint>": "<source joint>" or null, ...}`` (null: the joint
    follows its parent); ``ConfigError`` naming the file if it is not one."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise ConfigError(path, f"is not valid JSON: {e.msg} (line {e.lineno})") from None
    except UnicodeDecodeError:
        raise ConfigError(path, "is not a UTF-8 text file") from None
    if not isinstance(data, dict) or not all(
        isinstance(k, str) and (v is None or isinstance(v, str)) for k, v in data.items()
    ):
        raise ConfigError(
            path,
            'must be a JSON object of joint names, {"<target joint>": "<source joint>" or null}',
        )
    return data


def parse_up(text: str | None) -> np.ndarray | None:
    """``"y"``, ``"+z"``, ``"-y"`` … → the unit axis; ``ConfigError`` (naming ``--up``) else."""
    if text is None:
        return None
    t = text.strip().lower()
    sign = -1.0 if t.startswith("-") else 1.0
    axis = t.lstrip("+-")
    if axis not in _AXES:
        raise ConfigError("--up", f"must be an axis such as y, z or -z, got {text!r}")
    out = np.zeros(3)
    out[_AXES[axis]] = sign
    return out


def axis_name(v: np.ndarray) -> str:
    k = int(np.argmax(np.abs(v)))
    return ("+" if v[k] > 0 else "-") + "XYZ"[k]
