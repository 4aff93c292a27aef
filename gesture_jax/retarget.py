"""Retargeting: a clip's motion onto another skeleton (its hierarchy, names, offsets, channels).

Joints are matched by name (:func:`match_joints`): case-insensitively, without namespaces and
rig prefixes (``mixamorig:``, ``Bip01``, ``DEF-``), with the side written any common way
(``Left``/``Right``/``L``/``R`` in front or ``_l``/``_r`` behind), numbers compared as numbers
(``Spine1`` = ``Spine_01``) and the usual synonyms (``UpperArm`` = ``Arm``, ``LowerArm`` =
``ForeArm``, ``Thigh`` = ``UpLeg``, ``Calf`` = ``Leg``, ``Clavicle`` = ``Shoulder``, ``Pelvis`` =
``Hips``, ``index_01_l`` = ``LeftHandIndex1``); a JSON name map (:func:`read_name_map`) settles
the rest.

Rotations are transferred in the global frame relative to each skeleton's rest pose (all rotation
channels zero, the BVH bind pose): a matched target joint gets
``G_target = G_source · R_source_restᵀ · A · R_target_rest`` with ``R_rest = I`` in that pose, and
``A`` the rotation that turns the target's rest bone directions (towards its matched children and
End Sites) onto the source's, so a T-pose source drives an A-pose target correctly. Target bone
lengths are kept (position channels below the root stay at the OFFSET), the root follows the
source root's displacement from rest scaled by the ratio of the two skeletons' sizes, and
unmatched target joints are held at rest (zero local rotation). Both skeletons are assumed to
share world axes (BVH is conventionally Y up).
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping

import numpy as np

from gesture_jax import kinematics
from gesture_jax.bvh import Clip
from gesture_jax.errors import BvhError, ConfigError

_PREFIX = re.compile(
    r"^(mixamorig\d*|bip\d*|def|character\d*)(?=[\s_\-.:]|[A-Z]|$)[\s_\-.:]*", re.I
)
_TOKEN = re.compile(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|\d+")
_SIDES = {"l": "left", "left": "left", "r": "right", "right": "right"}
_FILLER = {"joint", "jnt", "bone", "bn"}
_FINGERS = {"thumb", "index", "middle", "ring", "pinky", "little", "pinkie"}
_SYNONYMS = {
    "upperarm": "arm",
    "lowerarm": "forearm",
    "wrist": "hand",
    "clavicle": "shoulder",
    "collar": "shoulder",
    "thigh": "upleg",
    "upperleg": "upleg",
    "calf": "leg",
    "lowerleg": "leg",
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


def canonical_name(name: str) -> str:
    """The key two joint names are matched by: ``"mixamorig:LeftArm"``, ``"L_UpperArm"`` and
    ``"upperarm_l"`` all give ``"left arm"``; ``"Spine_01"`` and ``"Spine1"`` give ``"spine 1"``."""
    base = re.split(r"[:|]", name)[-1]
    base = _PREFIX.sub("", base)
    tokens = [t.lower() for t in _TOKEN.findall(base)]
    side = ""
    if tokens and tokens[0] in _SIDES:
        side = _SIDES[tokens.pop(0)]
    elif tokens and tokens[-1] in _SIDES:
        side = _SIDES[tokens.pop()]
    tokens = [t for t in tokens if t not in _FILLER]
    if any(t in _FINGERS for t in tokens):
        tokens = [t for t in tokens if t != "hand"]
    word = "".join(t for t in tokens if not t.isdigit())
    word = _SYNONYMS.get(word, word)
    number = "".join(str(int(t)) for t in tokens if t.isdigit())
    return " ".join(part for part in (side, word, number) if part)


def read_name_map(path: str | os.PathLike) -> dict[str, str | None]:
    """A JSON object ``{"<target joint>": "<source joint>" or null, ...}`` (null: hold at rest);
    ``ConfigError`` naming the file if it is not one."""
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


def match_joints(
    source: Clip,
    target: Clip,
    name_map: Mapping[str, str | None] | None = None,
    *,
    map_path: str | os.PathLike | None = None,
) -> dict[int, int]:
    """Target joint index → source joint index, End Sites excluded.

    ``name_map`` entries come first (``None`` leaves a target joint unmatched), then identical
    names (ignoring case), then :func:`canonical_name`; a key shared by several source joints
    matches none of them. A name map naming joints either skeleton lacks is a ``ConfigError``
    (naming ``map_path``).
    """
    src = {j.name: i for i, j in enumerate(source.joints) if not j.is_end_site}
    tgt = {j.name: i for i, j in enumerate(target.joints) if not j.is_end_site}
    name_map = dict(name_map or {})
    for side, names, known in (
        ("target skeleton", name_map.keys(), tgt),
        ("source skeleton", [v for v in name_map.values() if v is not None], src),
    ):
        unknown = sorted({n for n in names if n not in known})
        if unknown:
            shown = ", ".join(unknown[:5]) + (
                f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
            )
            raise ConfigError(map_path, f"names joints the {side} does not have: {shown}")
    by_lower: dict[str, list[int]] = {}
    by_key: dict[str, list[int]] = {}
    for name, i in src.items():
        by_lower.setdefault(name.lower(), []).append(i)
        by_key.setdefault(canonical_name(name), []).append(i)
    matches = {}
    for name, i in tgt.items():
        if name in name_map:
            if name_map[name] is not None:
                matches[i] = src[name_map[name]]
            continue
        for table, key in ((by_lower, name.lower()), (by_key, canonical_name(name))):
            if len(table.get(key, ())) == 1:
                matches[i] = table[key][0]
                break
    return matches


def _rest_positions(clip: Clip) -> np.ndarray:
    """Node positions (N, 3) with every rotation zero and translations at the OFFSETs."""
    rest = np.zeros((len(clip.joints), 3))
    for j, joint in enumerate(clip.joints):
        rest[j] = joint.offset + (rest[joint.parent] if joint.parent >= 0 else 0.0)
    return rest


def _is_below(clip: Clip, node: int, ancestor: int) -> bool:
    while node >= 0:
        if node == ancestor:
            return True
        node = clip.joints[node].parent
    return False


def _alignments(source: Clip, target: Clip, matches: dict[int, int]) -> dict[int, np.ndarray]:
    """Per matched target joint, the rotation A turning its rest bone directions onto the source's.

    The directions run to the nearest matched target joints below it (whose sources lie below
    its source) and to its End Sites when its source has exactly one End Site; Kabsch/SVD for
    two or more independent directions, the minimal rotation for one, the nearest matched
    ancestor's A for none.
    """
    rest_s, rest_t = _rest_positions(source), _rest_positions(target)
    children = [[] for _ in target.joints]
    for k, joint in enumerate(target.joints):
        if joint.parent >= 0:
            children[joint.parent].append(k)
    src_end = {}
    for k, joint in enumerate(source.joints):
        if joint.is_end_site:
            src_end.setdefault(joint.parent, []).append(k)
    out: dict[int, np.ndarray] = {}
    for j in range(len(target.joints)):  # parents first
        if j not in matches:
            continue
        s = matches[j]
        pairs, stack = [], list(children[j])
        while stack:
            k = stack.pop()
            if k in matches:
                if _is_below(source, matches[k], s) and matches[k] != s:
                    pairs.append((rest_t[k] - rest_t[j], rest_s[matches[k]] - rest_s[s]))
            elif target.joints[k].is_end_site:
                if len(src_end.get(s, ())) == 1:
                    pairs.append((rest_t[k] - rest_t[j], rest_s[src_end[s][0]] - rest_s[s]))
            else:
                stack.extend(children[k])
        pairs = [
            (u / np.linalg.norm(u), v / np.linalg.norm(v))
            for u, v in pairs
            if np.linalg.norm(u) > 1e-6 and np.linalg.norm(v) > 1e-6
        ]
        if pairs:
            u, v = (np.array(x) for x in zip(*pairs))
            sv = np.linalg.svd(u, compute_uv=False)
            if len(pairs) >= 2 and sv[1] > 0.05 * sv[0]:
                out[j] = kinematics.kabsch(u, v[None])[0]
            else:
                out[j] = kinematics.swing(u[:1], v[:1])[0]
            continue
        p = target.joints[j].parent
        while p >= 0 and p not in out:
            p = target.joints[p].parent
        out[j] = out[p] if p >= 0 else np.eye(3)
    return out


def _size(rest: np.ndarray) -> float:
    """RMS distance of points from their centroid: a scale that needs no up axis."""
    return float(np.sqrt(np.mean(np.sum((rest - rest.mean(0)) ** 2, axis=-1))))


def retarget(
    motion: Clip,
    target: Clip,
    name_map: Mapping[str, str | None] | None = None,
    *,
    target_path: str | os.PathLike | None = None,
    map_path: str | os.PathLike | None = None,
) -> Clip:
    """``motion`` (a clip on its own skeleton) on ``target``'s skeleton, same frame time.

    ``BvhError`` (naming ``target_path``) if no joint can be matched; ``ConfigError`` (naming
    ``map_path``) for a name map naming unknown joints.
    """
    matches = match_joints(motion, target, name_map, map_path=map_path)
    if not matches:
        raise BvhError(
            target_path,
            "no joint matches one of the source skeleton's by name "
            f"(source joints: {', '.join(n for n in motion.joint_names[:6])}, ...); "
            "map them with a JSON name map",
        )
    align = _alignments(motion, target, matches)
    src_glob = kinematics.global_rotations(motion)
    src_pos = kinematics.positions(motion)
    t, n = motion.num_frames, len(target.joints)
    glob = np.empty((t, n, 3, 3))
    values = np.zeros((t, target.num_channels))
    starts = target.channel_starts
    rest_s, rest_t = _rest_positions(motion), _rest_positions(target)
    matched = sorted(matches)
    scale = _size(rest_t[matched]) / max(_size(rest_s[[matches[j] for j in matched]]), 1e-9)
    root_src = matches.get(0, 0)
    root_pos = rest_t[0] + scale * (src_pos[:, root_src] - rest_s[root_src])
    for j, joint in enumerate(target.joints):
        parent = np.eye(3) if joint.parent < 0 else glob[:, joint.parent]
        glob[:, j] = src_glob[:, matches[j]] @ align[j] if j in matches else parent
        rot = [k for k, c in enumerate(joint.channels) if c.endswith("rotation")]
        local = np.swapaxes(parent, -1, -2) @ glob[:, j]
        axes = "".join(joint.channels[k][0] for k in rot)
        values[:, starts[j] + np.array(rot, dtype=np.int64)] = kinematics.matrices_to_channels(
            local, axes
        )
        if len(rot) < 3:  # what the joint's channels can express decides its children's frame
            glob[:, j] = parent @ kinematics.euler_matrices(
                axes, values[:, starts[j] + np.array(rot, dtype=np.int64)]
            )
        for k, c in enumerate(joint.channels):
            if c.endswith("position"):
                axis = "XYZ".index(c[0])
                values[:, starts[j] + k] = root_pos[:, axis] if j == 0 else joint.offset[axis]
    return target.with_values(values, motion.frame_time)
