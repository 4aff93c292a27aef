"""Retargeting: a clip's motion onto another skeleton, matched by structure with names as hints.

The matcher (:func:`match`) finds the same chains in both skeletons from their hierarchy and rest
geometry (see docs/retargeting.md): the two hands and two feet are the four leaves farthest apart
along the tree, the chest is where the arms meet and the hips where the legs meet; along each limb
the upper arm and forearm (thigh and shin) are placed by their lengths, the hand at the last
branching joint (the fingers); the spine runs from the hips to the chest and the neck from the
chest to the head. Names only settle what the geometry leaves open: which side is left (else the
feet give the facing), and ties between equally good splits of a limb. A JSON name map
(:func:`read_name_map`) pins joints (and sides) where both fail.

Rotations are transferred in the global frame relative to each skeleton's rest pose (all rotation
channels zero): a target joint gets ``G_target = W · G_source · Wᵀ · B`` where ``W`` turns the
source's world (up, left, forward) into the target's, so Z-up targets stay Z-up, and ``B`` turns
the joint's rest bone directions onto the source's (so an A-pose target follows a T-pose source).
Chains of different lengths are resampled by arc length: a target joint between two landmarks
gets the source's rotation at the same fraction of that chain (interpolated between the source's
segments), so one ``Chest`` gets the composed spine and a longer spine shares it out. Joints off
the chains (twist bones, props, unmatched fingers) follow their parent (zero local rotation); a
limb that cannot be matched is a ``BvhError``, never a limb held at rest.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from gesture_jax import kinematics
from gesture_jax.bvh import Clip
from gesture_jax.errors import BvhError, ConfigError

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
ARM_ROLES = ("collar", "upper arm", "forearm", "hand")
LEG_ROLES = ("hip", "upper leg", "lower leg", "foot")
_AXES = {"x": 0, "y": 1, "z": 2}


def _parts(name: str) -> tuple[str, list[str]]:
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
    side, tokens = _parts(name)
    if any(t in _FINGERS for t in tokens):
        tokens = [t for t in tokens if t != "hand"]
    word = "".join(t for t in tokens if not t.isdigit())
    word = _SYNONYMS.get(word, word)
    number = "".join(str(int(t)) for t in tokens if t.isdigit())
    return " ".join(part for part in (side, word, number) if part)


def _roles(name: str) -> set[str]:
    _, tokens = _parts(name)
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


def _axis_name(v: np.ndarray) -> str:
    k = int(np.argmax(np.abs(v)))
    return ("+" if v[k] > 0 else "-") + "XYZ"[k]


# ----------------------------------------------------------------------------- structure


def _rest_positions(clip: Clip) -> np.ndarray:
    """Node positions (N, 3) with every rotation zero and translations at the OFFSETs."""
    rest = np.zeros((len(clip.joints), 3))
    for j, joint in enumerate(clip.joints):
        rest[j] = joint.offset + (rest[joint.parent] if joint.parent >= 0 else 0.0)
    return rest


@dataclass(frozen=True)
class Chain:
    """One chain of a skeleton: its landmarks ``(role, node or None)`` in order, the path of
    nodes from the first landmark to the last (inclusive), and the leaf its last bone points to."""

    landmarks: tuple[tuple[str, int | None], ...]
    path: tuple[int, ...]
    tail: int | None

    def node(self, role: str) -> int | None:
        return dict(self.landmarks).get(role)


@dataclass(frozen=True)
class Body:
    """Where a skeleton's chains are (node indices) and which way it faces at rest."""

    hips: int
    chains: dict[str, Chain]
    up: np.ndarray
    left: np.ndarray

    @property
    def basis(self) -> np.ndarray:
        """Columns left, up, forward (``forward = left × up``)."""
        return np.stack([self.left, self.up, np.cross(self.left, self.up)], axis=1)


class _Tree:
    def __init__(self, clip: Clip):
        self.clip = clip
        self.parents = [j.parent for j in clip.joints]
        self.children: list[list[int]] = [[] for _ in clip.joints]
        for k, p in enumerate(self.parents):
            if p >= 0:
                self.children[p].append(k)
        self.rest = _rest_positions(clip)
        self.length = np.array(
            [
                0.0 if p < 0 else float(np.linalg.norm(j.offset))
                for j, p in zip(clip.joints, self.parents)
            ]
        )
        self.cum = np.zeros(len(clip.joints))
        self.depth = np.zeros(len(clip.joints), dtype=int)
        for k, p in enumerate(self.parents):
            if p >= 0:
                self.cum[k] = self.cum[p] + self.length[k]
                self.depth[k] = self.depth[p] + 1
        self.leaves = [k for k, c in enumerate(self.children) if not c]

    def ancestors(self, k: int) -> list[int]:
        out = []
        while k >= 0:
            out.append(k)
            k = self.parents[k]
        return out

    def lca(self, a: int, b: int) -> int:
        up = set(self.ancestors(a))
        return next(k for k in self.ancestors(b) if k in up)

    def path(self, top: int, bottom: int) -> list[int]:
        """Nodes from ``top`` down to ``bottom`` (a descendant), inclusive."""
        out = []
        for k in self.ancestors(bottom):
            out.append(k)
            if k == top:
                return out[::-1]
        raise ValueError("not a descendant")

    def distance(self, a: int, b: int) -> float:
        return float(self.cum[a] + self.cum[b] - 2.0 * self.cum[self.lca(a, b)])

    def subtree(self, k: int) -> list[int]:
        out, stack = [], [k]
        while stack:
            n = stack.pop()
            out.append(n)
            stack.extend(self.children[n])
        return out

    def name(self, k: int) -> str:
        return self.clip.joints[k].name


def _hinge(ratio: float, low: float, high: float, width: float = 0.3) -> float:
    x = math.log(max(ratio, 1e-9))
    return (max(0.0, math.log(low) - x, x - math.log(high)) / width) ** 2


MAX_COST = 12.0  # a lower/upper bone ratio ~2× off the human one (3.5 σ of the prior)
_ARM_PRIOR = dict(ratio=0.85, before=(0.25, 1.5), after=(0.05, 1.0))
_LEG_PRIOR = dict(ratio=0.95, before=(1e-3, 0.6), after=(0.1, 1.0))


def _split_limb(tree: _Tree, path: list[int], roles: tuple[str, ...], pins: dict[int, str]):
    """The best (before, upper, lower, end) landmark indices into ``path`` (path[0] = the chest or
    hips, path[-1] = the limb's end leaf), or None if the limb has too few joints.

    Scored by the bone-length prior (lower bone / upper bone, the bones before and after), the
    hand at or below the last branching joint, names that contradict a role, and ``pins`` (node →
    role) from a name map, which must hold.
    """
    prior = _ARM_PRIOR if roles[0] == "collar" else _LEG_PRIOR
    arc = np.concatenate([[0.0], np.cumsum(tree.length[path[1:]])])
    last = len(path) - 1
    branching = [i for i in range(1, last) if len(tree.children[path[i]]) >= 2]
    lowest = max(branching) if branching and roles[0] == "collar" else None
    names = [_roles(tree.name(k)) for k in path]
    best, best_cost = None, math.inf
    for s in range(1, last - 2):
        for e in range(s + 1, last - 1):
            for w in range(e + 1, last):
                upper, lower = arc[e] - arc[s], arc[w] - arc[e]
                before, after = arc[s], arc[last] - arc[w]
                if upper <= 1e-9 or lower <= 1e-9:
                    continue
                cost = (math.log(lower / upper / prior["ratio"]) / 0.2) ** 2
                cost += _hinge(max(before, 1e-9) / upper, *prior["before"])
                cost += _hinge(max(after, 1e-9) / upper, *prior["after"])
                if lowest is not None:  # the hand where the fingers branch, not inside one
                    cost += -0.5 if w == lowest else (2.0 if w > lowest else 0.0)
                role_of = {s: roles[1], e: roles[2], w: roles[3]}
                if s >= 2:
                    role_of[s - 1] = roles[0]
                ok = True
                for i in range(1, last):
                    segment = roles[0] if i < s else role_of.get(max(r for r in role_of if r <= i))
                    role = role_of.get(i)
                    if path[i] in pins and pins[path[i]] != (role or ""):
                        ok = False
                        break
                    if names[i] and "finger" not in names[i]:
                        if role is not None and role not in names[i]:
                            cost += 1.0
                        elif role is None and segment not in names[i]:
                            cost += 0.5
                if ok and cost < best_cost:
                    best, best_cost = (s - 1 if s >= 2 else None, s, e, w), cost
    return best if best_cost <= MAX_COST else None


def _find_body(
    clip: Clip,
    up: np.ndarray | None,
    pins: dict[int, tuple[str, str]],
    path: str | os.PathLike | None,
) -> Body:
    """The chains of ``clip``; ``pins`` maps nodes to (chain, role) a name map fixed."""
    tree = _Tree(clip)

    def refuse(problem: str):
        raise BvhError(path, problem)

    leaves = tree.leaves
    if len(leaves) < 4:
        refuse(f"has {len(leaves)} end points: a body needs two hands and two feet")
    ends = [max(leaves, key=lambda k: tree.cum[k])]
    while len(ends) < 4:
        ends.append(max(leaves, key=lambda k: min(tree.distance(k, e) for e in ends)))
    pairings = [((0, 1), (2, 3)), ((0, 2), (1, 3)), ((0, 3), (1, 2))]
    found = []
    for p, q in pairings:
        a, b = (tree.lca(ends[i], ends[j]) for i, j in (p, q))
        if a == b:
            continue
        common = tree.lca(a, b)  # the hips: b itself where the legs meet on the spine's way
        if common == b or (common != a and tree.distance(common, a) > tree.distance(common, b)):
            arms, legs, chest = p, q, a
        else:
            arms, legs, chest = q, p, b
        found.append((chest, common, [ends[i] for i in arms], [ends[i] for i in legs]))
    if len(found) != 1:
        refuse(
            "has no clear pair of arms and pair of legs (one pair of end points must meet "
            f"farther from the hips than the other; end points "
            f"{', '.join(tree.name(e) for e in ends)})"
        )
    chest, hips, hands, feet = found[0]
    chains: dict[str, Chain] = {}
    limbs = {}
    for kind, limb_ends, top, roles in (
        ("arm", hands, chest, ARM_ROLES),
        ("leg", feet, hips, LEG_ROLES),
    ):
        for end in limb_ends:
            nodes = tree.path(top, end)
            limb_pins = {k: pins[k][1] for k in nodes if k in pins}
            split = _split_limb(tree, nodes, roles, limb_pins)
            if split is None:
                joints = [tree.name(k) for k in nodes[1:] if not clip.joints[k].is_end_site]
                refuse(
                    f"the {kind} ending at {tree.name(end)} cannot be matched: its joints "
                    f"{', '.join(joints) or '(none)'} do not make {', '.join(roles[1:])}; map "
                    f"them with --name-map, e.g. "
                    + json.dumps(dict(zip(joints[-3:], _example_sources(kind))))
                )
            landmarks = tuple(
                (role, None if i is None else nodes[i]) for role, i in zip(roles, split)
            )
            limbs[end] = (kind, nodes, landmarks)
    # head: the leaf farthest from the chest outside the arms
    arm_nodes = {k for end in hands for k in tree.subtree(tree.path(chest, end)[1])}
    head_leaves = [k for k in tree.subtree(chest) if k in set(leaves) and k not in arm_nodes]
    if up is None:
        ankles = np.mean([tree.rest[dict(limbs[f][2])["foot"]] for f in feet], axis=0)
        raw = tree.rest[chest] - ankles
        if np.linalg.norm(raw) < 1e-9:
            refuse("has its chest and feet in one place at rest: give its up axis with --up")
        up = np.zeros(3)
        k = int(np.argmax(np.abs(raw)))
        up[k] = np.sign(raw[k])
    # sides: a name map first, then names, then the feet's facing
    sides = {}
    for end, (_, nodes, _) in limbs.items():
        pinned = {pins[k][0].split()[0] for k in nodes if k in pins}
        named = [_parts(tree.name(k))[0] for k in nodes[1:]]
        votes = {s: named.count(s) for s in ("left", "right")}
        if len(pinned) == 1:
            sides[end] = pinned.pop()
        elif votes["left"] != votes["right"]:
            sides[end] = max(votes, key=votes.get)
    other = {"left": "right", "right": "left"}
    pairs = {"arm": hands, "leg": feet}
    for pair in pairs.values():
        known = [e for e in pair if e in sides]
        if len(known) == 1 or (len(known) == 2 and sides[pair[0]] == sides[pair[1]]):
            a = known[0]
            sides[pair[1] if a == pair[0] else pair[0]] = other[sides[a]]

    def root_of(e):
        return tree.rest[tree.path(chest if e in hands else hips, e)[1]]

    for kind, pair in pairs.items():
        if all(e in sides for e in pair):
            continue
        done = [p for p in pairs.values() if all(e in sides for e in p)]
        if done:  # the other pair's sides give the left direction
            a, b = sorted(done[0], key=lambda e: sides[e] != "left")
            left_dir = root_of(a) - root_of(b)
        else:  # the feet's facing
            forward = np.zeros(3)
            for f in feet:
                v = tree.rest[f] - tree.rest[dict(limbs[f][2])["foot"]]
                forward += v - up * (v @ up)
            if np.linalg.norm(forward) < 0.05 * tree.distance(hips, feet[0]):
                names = ", ".join(
                    tree.name(tree.path(chest if kind == "arm" else hips, e)[1]) for e in pair
                )
                role = "upper arm" if kind == "arm" else "upper leg"
                first = tree.name(dict(limbs[pair[0]][2])[role])
                source = "LeftArm" if kind == "arm" else "LeftUpLeg"
                refuse(
                    f"cannot tell the left {kind} from the right ({names}: neither the names "
                    f"nor the feet say); map one with --name-map, e.g. "
                    + json.dumps({first: source})
                )
            left_dir = np.cross(up, forward)
        a, b = pair
        left_a = (root_of(a) - root_of(b)) @ left_dir > 0
        sides[a], sides[b] = ("left", "right") if left_a else ("right", "left")
    left = np.zeros(3)
    for end, (kind, nodes, landmarks) in limbs.items():
        role = "upper arm" if kind == "arm" else "upper leg"
        sign = 1.0 if sides[end] == "left" else -1.0
        left += sign * tree.rest[dict(landmarks)[role]]
        name = f"{sides[end]} {kind}"
        if name in chains:
            refuse(f"has two {name}s ({', '.join(tree.name(e) for e in (hands + feet))})")
        chains[name] = Chain(
            landmarks=((("chest" if kind == "arm" else "hips"), nodes[0]),) + landmarks,
            path=tuple(nodes[: nodes.index(landmarks[-1][1]) + 1]),
            tail=end,
        )
    left -= up * (left @ up)
    if np.linalg.norm(left) < 1e-9:
        refuse("has its left and right limbs in one place at rest")
    left /= np.linalg.norm(left)
    chains["spine"] = Chain((("hips", hips), ("chest", chest)), tuple(tree.path(hips, chest)), None)
    if head_leaves:
        end = max(head_leaves, key=lambda k: tree.distance(chest, k))
        nodes = tree.path(chest, end)
        heads = [k for i, k in enumerate(nodes[1:-1], 1) if tree.length[nodes[i + 1]] > 1e-9]
        if heads:
            head = heads[-1]
            chains["neck"] = Chain(
                (("chest", chest), ("head", head)), tuple(nodes[: nodes.index(head) + 1]), end
            )
    return Body(hips, chains, up, left)


def _example_sources(kind: str) -> list[str]:
    return (
        ["LeftArm", "LeftForeArm", "LeftHand"]
        if kind == "arm"
        else ["LeftUpLeg", "LeftLeg", "LeftFoot"]
    )


# ----------------------------------------------------------------------------- matching


def _fractions(tree: _Tree, nodes: list[int]) -> np.ndarray:
    arc = np.concatenate([[0.0], np.cumsum(tree.length[nodes[1:]])])
    return arc / arc[-1] if arc[-1] > 1e-9 else np.zeros_like(arc)


def _point(tree: _Tree, nodes: list[int], x: float) -> np.ndarray:
    """The rest position at arc fraction ``x`` along ``nodes``."""
    c = _fractions(tree, nodes)
    i = int(np.clip(np.searchsorted(c, x, side="right") - 1, 0, len(nodes) - 2))
    span = c[i + 1] - c[i]
    w = 0.0 if span <= 1e-12 else (x - c[i]) / span
    return (1 - w) * tree.rest[nodes[i]] + w * tree.rest[nodes[i + 1]]


def _field(tree: _Tree, nodes: list[int], y: float) -> tuple[int, int, float]:
    """The source rotation at arc fraction ``y`` along ``nodes``: (joint a, joint b, weight of
    b), interpolated between the midpoints of the bones (each owned by its upper joint)."""
    c = _fractions(tree, nodes)
    mids = [((c[i] + c[i + 1]) / 2, nodes[i]) for i in range(len(nodes) - 1) if c[i + 1] > c[i]]
    if not mids:
        return nodes[0], nodes[0], 0.0
    if y <= mids[0][0]:
        return mids[0][1], mids[0][1], 0.0
    for (ma, a), (mb, b) in zip(mids, mids[1:]):
        if y <= mb:
            return a, b, (y - ma) / (mb - ma)
    return mids[-1][1], mids[-1][1], 0.0


def _ends(clip: Clip, k: int) -> list[int]:
    """The nearest nodes below ``k`` that lie away from it at rest (through zero-length bones):
    where the bone from ``k`` points (the mean of these)."""
    rest = _rest_positions(clip)
    children = [c for c, j in enumerate(clip.joints) if j.parent == k]
    out = []
    while children:
        c = children.pop()
        if np.linalg.norm(rest[c] - rest[k]) > 1e-9:
            out.append(c)
        else:
            children.extend(i for i, j in enumerate(clip.joints) if j.parent == c)
    return sorted(out)


def _mean_child(tree: _Tree, k: int) -> np.ndarray | None:
    """Where the bone from ``k`` points at rest: to the knuckle of its central digit where it
    has two or more (a hand's middle finger; metacarpals by the wrist do not count), else to the
    mean of its nearest nodes."""
    runs = _digits(tree, k)
    if len(runs) >= 2:
        dirs = [tree.rest[r[_knuckle(tree, k, r)]] - tree.rest[k] for r in runs]
        return dirs[_central(dirs)]
    kids = _ends(tree.clip, k)
    return None if not kids else tree.rest[kids].mean(axis=0) - tree.rest[k]


def _frame_rotation(pairs: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray | None:
    """The rotation turning the first pair's first direction exactly onto its second, and the
    second pair's as near as that allows (None unless the two directions are independent)."""
    (a, b), (c, d) = pairs[:2]

    def frame(x, y):
        x = x / np.linalg.norm(x)
        y = y - x * (x @ y)
        if np.linalg.norm(y) < 1e-6:
            return None
        y = y / np.linalg.norm(y)
        return np.stack([x, y, np.cross(x, y)], axis=1)

    ft, fs = frame(a, c), frame(b, d)
    return None if ft is None or fs is None else fs @ ft.T


def _rotation(pairs: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray | None:
    """The rotation turning the first directions onto the second (Kabsch where two or more are
    independent, else the minimal rotation of the first pair); None without pairs."""
    pairs = [
        (u / np.linalg.norm(u), v / np.linalg.norm(v))
        for u, v in pairs
        if np.linalg.norm(u) > 1e-6 and np.linalg.norm(v) > 1e-6
    ]
    if not pairs:
        return None
    u, v = (np.array(x) for x in zip(*pairs))
    sv = np.linalg.svd(u, compute_uv=False)
    if len(pairs) >= 2 and sv[1] > 0.05 * sv[0]:
        return kinematics.kabsch(u, v[None])[0]
    return kinematics.swing(u[:1], v[:1])[0]


@dataclass(frozen=True)
class Matching:
    """How a target skeleton follows a source skeleton: per target joint the source rotation
    (joints ``a``, ``b`` and the weight of ``b``; None: follows its parent) and its rest
    alignment ``B``; the world turn ``W`` (source axes → target axes); the root's scale."""

    source: Clip
    target: Clip
    body_source: Body
    body_target: Body
    sources: dict[int, tuple[int, int, float]]
    align: dict[int, np.ndarray]
    how: dict[int, str]
    world: np.ndarray
    scale: float

    def apply(self, motion: Clip) -> Clip:
        """``motion`` (on the source skeleton) on the target skeleton, same frame time."""
        return _apply(self, motion)

    def report(self, motion: Clip, out: Clip | None = None) -> dict:
        """The matching as data: each target joint's source, the up axes, and per chain the
        retargeting error: the mean angle (degrees, over frames and the chain's bones) between
        each target bone's direction and its source bone's, in the target's world, after the
        rest alignment; per bone also that angle with the source at rest (where two rigs' bones
        differ in shape, e.g. level against sloping hip bones, no rotation removes it)."""
        return _report(self, motion, self.apply(motion) if out is None else out)


def match(
    source: Clip,
    target: Clip,
    name_map: Mapping[str, str | None] | None = None,
    *,
    up: str | np.ndarray | None = None,
    target_path: str | os.PathLike | None = None,
    map_path: str | os.PathLike | None = None,
) -> Matching:
    """Match ``target``'s chains to ``source``'s (see the module notes).

    ``up``: the target's up axis (``"z"``, ``"-y"`` …; default: found from the rest pose).
    ``BvhError`` (naming ``target_path``) for a target whose arms or legs cannot be matched;
    ``ConfigError`` (naming ``map_path``) for a name map naming joints either skeleton lacks.
    """
    name_map = dict(name_map or {})
    src_names = {j.name: i for i, j in enumerate(source.joints) if not j.is_end_site}
    tgt_names = {j.name: i for i, j in enumerate(target.joints) if not j.is_end_site}
    for side, names, known in (
        ("target skeleton", name_map.keys(), tgt_names),
        ("source skeleton", [v for v in name_map.values() if v is not None], src_names),
    ):
        unknown = sorted({n for n in names if n not in known})
        if unknown:
            shown = ", ".join(unknown[:5]) + (
                f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
            )
            raise ConfigError(map_path, f"names joints the {side} does not have: {shown}")
    if isinstance(up, str):
        up = parse_up(up)
    body_s = _find_body(source, None, {}, "the source skeleton")
    role_of = {}
    for chain_name, chain in body_s.chains.items():
        for k in chain.path:
            role_of.setdefault(k, (chain_name, ""))
        for role, k in chain.landmarks:
            if k is not None and role not in ("chest", "hips"):
                role_of[k] = (chain_name, role)
    pins = {
        tgt_names[t]: role_of[src_names[s]]
        for t, s in name_map.items()
        if s is not None
        and src_names[s] in role_of
        and "spine" not in role_of[src_names[s]][0]
        and "neck" not in role_of[src_names[s]][0]
    }
    body_t = _find_body(target, up, pins, target_path)
    ts, ss = _Tree(target), _Tree(source)
    world = body_t.basis @ body_s.basis.T
    sources: dict[int, tuple[int, int, float]] = {}
    how: dict[int, str] = {}
    p_src: dict[int, np.ndarray] = {}
    nexts: dict[int, dict[int, None]] = {}
    lasts: dict[int, int] = {}
    for name, tc in body_t.chains.items():
        sc = body_s.chains.get(name)
        if sc is None:
            continue
        common = [r for r, k in tc.landmarks if k is not None and sc.node(r) is not None]
        for r in common:
            sources[tc.node(r)] = (sc.node(r), sc.node(r), 0.0)
            how[tc.node(r)] = f"{name}: {r}"
            p_src[tc.node(r)] = ss.rest[sc.node(r)]
        for ra, rb in zip(common, common[1:]):
            tp = list(tc.path[tc.path.index(tc.node(ra)) : tc.path.index(tc.node(rb)) + 1])
            sp = list(sc.path[sc.path.index(sc.node(ra)) : sc.path.index(sc.node(rb)) + 1])
            x = _fractions(ts, tp)
            for j in range(1, len(tp) - 1):
                sources[tp[j]] = _field(ss, sp, (x[j] + x[j + 1]) / 2)
                how[tp[j]] = f"{name}: between {ra} and {rb}"
                p_src[tp[j]] = _point(ss, sp, x[j])
        path = [k for k in tc.path if k in p_src]
        for a, b in zip(path, path[1:]):
            nexts.setdefault(a, {})[b] = None
        lasts[tc.node(common[-1])] = sc.node(common[-1])
    # below the last landmarks (fingers, toes): the same names
    for t_last, s_last in lasts.items():
        keys: dict[str, list[int]] = {}
        for k in ss.subtree(s_last)[1:]:
            if not source.joints[k].is_end_site:
                keys.setdefault(canonical_name(source.joints[k].name).split(" ", 1)[-1], []).append(
                    k
                )
        for k in ts.subtree(t_last)[1:]:
            if target.joints[k].is_end_site or k in sources:
                continue
            hit = keys.get(canonical_name(target.joints[k].name).split(" ", 1)[-1], [])
            if len(hit) == 1:
                sources[k] = (hit[0], hit[0], 0.0)
                how[k] = "name"
    for t, s in name_map.items():
        k = tgt_names[t]
        if s is None:
            sources.pop(k, None)
            how[k] = "name map: follows its parent"
        else:
            sources[k] = (src_names[s], src_names[s], 0.0)
            how[k] = "name map"
            p_src[k] = ss.rest[src_names[s]]
    forks = _fork_pairs(body_t, body_s, ts, ss, p_src, nexts)
    align = {}
    for k in range(len(target.joints)):  # parents first
        if k not in sources:
            continue
        s = sources[k][0]
        pairs = []
        if k in forks and len(forks[k]) == 2:
            rot = _frame_rotation([(u, world @ v) for u, v in forks[k]])
            if rot is not None:
                align[k] = rot
                continue
        if k in forks:
            pairs = forks[k]
        elif k in nexts and k in p_src:
            pairs += [
                (ts.rest[c] - ts.rest[k], p_src[c] - p_src[k]) for c in nexts[k] if c in p_src
            ]
        direct = _direct_pairs(
            ts, ss, sources, k, s, skip=set(nexts.get(k, ())), end_sites=k not in lasts
        )
        if k in lasts and k in p_src:
            u, v = _mean_child(ts, k), _mean_child(ss, lasts[k])
            if u is not None and v is not None:
                pairs.append((u, v))
        rot = _rotation([(u, world @ v) for u, v in pairs + direct])
        if rot is None:
            p = ts.parents[k]
            while p >= 0 and p not in align:
                p = ts.parents[p]
            rot = align[p] if p >= 0 else np.eye(3)
        if k in lasts:  # a hand with fingers: aligned on them alone (palms differ between rigs)
            digits = direct + _match_digits(ts, ss, sources, how, k, lasts[k], rot, world)
            if len(digits) >= 2:
                by_digits = _hand_rotation([(u, world @ v) for u, v in digits])
                rot = rot if by_digits is None else by_digits
        align[k] = rot
    legs = [c for c in ("left leg", "right leg")]
    height_t = np.mean(
        [(ts.rest[body_t.hips] - ts.rest[body_t.chains[c].node("foot")]) @ body_t.up for c in legs]
    )
    height_s = np.mean(
        [(ss.rest[body_s.hips] - ss.rest[body_s.chains[c].node("foot")]) @ body_s.up for c in legs]
    )
    scale = float(height_t / height_s) if height_s > 1e-9 and height_t > 1e-9 else 1.0
    return Matching(source, target, body_s, body_t, sources, align, how, world, scale)


def _digits(tree: _Tree, k: int) -> list[list[int]]:
    """The single-child runs of joints starting at each child of ``k`` (fingers, toes)."""
    out = []
    for c in tree.children[k]:
        run = []
        while not tree.clip.joints[c].is_end_site:
            run.append(c)
            if len(tree.children[c]) != 1:
                break
            c = tree.children[c][0]
        if run:
            out.append(run)
    return out


def _central(dirs: list[np.ndarray]) -> int:
    """The index of the direction nearest the mean of all (of five fingers, the middle one)."""
    unit = [d / max(np.linalg.norm(d), 1e-12) for d in dirs]
    mean = np.sum(unit, axis=0)
    return int(np.argmax([u @ mean for u in unit]))


def _hand_rotation(pairs: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray | None:
    """A hand's rest alignment from its digits: the central knuckle's direction exactly, the
    spread between the two digits farthest apart as near as that allows."""
    unit = [
        (u / np.linalg.norm(u), v / np.linalg.norm(v))
        for u, v in pairs
        if np.linalg.norm(u) > 1e-6 and np.linalg.norm(v) > 1e-6
    ]
    if len(unit) < 2:
        return None
    c = _central([u for u, _ in unit])
    mean_t, mean_s = unit[c]
    i, j = max(
        ((i, j) for i in range(len(unit)) for j in range(i + 1, len(unit))),
        key=lambda ij: -unit[ij[0]][0] @ unit[ij[1]][0],
    )
    spread = (unit[i][0] - unit[j][0], unit[i][1] - unit[j][1])
    return _frame_rotation([(mean_t, mean_s), spread])


def _knuckle(tree: _Tree, k: int, run: list[int]) -> int:
    """Where a digit starts to count: its first joint at least 40 % of the way from ``k`` to
    the digit's tip (past metacarpals and carpals that sit by the wrist)."""
    ends = [c for c in tree.children[run[-1]] if tree.clip.joints[c].is_end_site]
    tip = tree.rest[ends[0] if ends else run[-1]]
    far = np.linalg.norm(tip - tree.rest[k])
    for i, j in enumerate(run):
        if np.linalg.norm(tree.rest[j] - tree.rest[k]) >= 0.4 * far:
            return i
    return len(run) - 1


def _match_digits(ts, ss, sources, how, k, s, rot, world, max_deg=25.0) -> list:
    """Give the target's unmatched digits below ``k`` the source's below ``s`` whose rest
    direction from ``k`` to the knuckle (after the rest alignment ``rot``) is nearest, within
    ``max_deg``; joint by joint from the knuckles on. Returns the matched knuckles' direction
    pairs (to refine ``k``'s alignment)."""
    free_t = [d for d in _digits(ts, k) if not any(j in sources for j in d)]
    taken = {sources[j][0] for j in sources}
    free_s = [d for d in _digits(ss, s) if not any(j in taken for j in d)]
    if not free_t or not free_s:
        return []

    def unit(v):
        n = np.linalg.norm(v)
        return None if n < 1e-9 else v / n

    knuckles_t = [_knuckle(ts, k, d) for d in free_t]
    knuckles_s = [_knuckle(ss, s, d) for d in free_s]
    cands = []
    for i, dt in enumerate(free_t):
        u = unit(rot @ (ts.rest[dt[knuckles_t[i]]] - ts.rest[k]))
        for j, dsrc in enumerate(free_s):
            v = unit(world @ (ss.rest[dsrc[knuckles_s[j]]] - ss.rest[s]))
            if u is not None and v is not None:
                cands.append((float(np.degrees(np.arccos(np.clip(u @ v, -1, 1)))), i, j))
    pairs, used_t, used_s = [], set(), set()
    for angle, i, j in sorted(cands):
        if angle > max_deg or i in used_t or j in used_s:
            continue
        used_t.add(i)
        used_s.add(j)
        dt, dsrc, kt, ks = free_t[i], free_s[j], knuckles_t[i], knuckles_s[j]
        for n, joint in enumerate(dt[kt:]):  # joints before the knuckle follow the hand
            sj = dsrc[min(ks + n, len(dsrc) - 1)]
            sources[joint] = (sj, sj, 0.0)
            how[joint] = "digit direction"
        pairs.append((ts.rest[dt[kt]] - ts.rest[k], ss.rest[dsrc[ks]] - ss.rest[s]))
    return pairs


def _fork_pairs(body_t: Body, body_s: Body, ts: _Tree, ss: _Tree, p_src, nexts) -> dict:
    """Rest directions of the hips and the chest: along the spine (or neck) and from the right
    limb to the left. Where the limbs branch, their bones' rest directions need not agree
    between two rigs (clavicles up or level, hip bones down or level); these two axes do."""
    out = {}
    for fork, along, limb, role in (
        ("hips", "spine", "leg", "upper leg"),
        ("chest", "neck", "arm", "upper arm"),
    ):
        tc = body_t.chains["spine"]
        k = tc.node(fork)
        chain_t, chain_s = body_t.chains.get(along), body_s.chains.get(along)
        pairs = []
        if chain_t is not None and chain_s is not None:
            nxt = [c for c in nexts.get(k, ()) if c in chain_t.path]
            far = chain_t.path[-1] if fork == "chest" else tc.node("chest")
            for c in nxt + [far]:
                u, v = ts.rest[c] - ts.rest[k], p_src[c] - p_src[k]
                if np.linalg.norm(u) > 1e-6 and np.linalg.norm(v) > 1e-6:
                    pairs.append((u, v))
                    break
        sides = [body_t.chains.get(f"{side} {limb}") for side in ("left", "right")]
        srcs = [body_s.chains.get(f"{side} {limb}") for side in ("left", "right")]
        if all(c is not None for c in sides + srcs):
            pairs.append(
                (
                    ts.rest[sides[0].node(role)] - ts.rest[sides[1].node(role)],
                    ss.rest[srcs[0].node(role)] - ss.rest[srcs[1].node(role)],
                )
            )
        if pairs:
            out[k] = pairs
    return out


def _direct_pairs(ts: _Tree, ss: _Tree, sources, k: int, s: int, skip: set[int], end_sites=True):
    """Directions from target joint ``k`` to the nearest assigned joints below it whose sources
    lie below ``s``, and (``end_sites``) to its End Sites when ``s`` has exactly one."""
    pairs = []
    ends = [c for c in ss.children[s] if ss.clip.joints[c].is_end_site]
    stack = [c for c in ts.children[k] if c not in skip]
    below = set(ss.subtree(s)[1:])
    while stack:
        c = stack.pop()
        if c in sources:
            if sources[c][0] in below:
                pairs.append((ts.rest[c] - ts.rest[k], ss.rest[sources[c][0]] - ss.rest[s]))
        elif ts.clip.joints[c].is_end_site:
            if len(ends) == 1 and end_sites:
                pairs.append((ts.rest[c] - ts.rest[k], ss.rest[ends[0]] - ss.rest[s]))
        else:
            stack.extend(ts.children[c])
    return pairs


def _blend(glob: np.ndarray, a: int, b: int, w: float) -> np.ndarray:
    if a == b or w <= 0.0:
        return glob[:, a]
    if w >= 1.0:
        return glob[:, b]
    rel = np.swapaxes(glob[:, a], -1, -2) @ glob[:, b]
    step = Rotation.from_rotvec(w * Rotation.from_matrix(rel).as_rotvec()).as_matrix()
    return glob[:, a] @ step


def _apply(m: Matching, motion: Clip) -> Clip:
    if len(motion.joints) != len(m.source.joints):
        raise ValueError("the motion is not on the matching's source skeleton")
    target = m.target
    src_glob = kinematics.global_rotations(motion)
    src_pos = kinematics.positions(motion)
    t, n = motion.num_frames, len(target.joints)
    glob = np.empty((t, n, 3, 3))
    values = np.zeros((t, target.num_channels))
    starts = target.channel_starts
    rest_s, rest_t = _rest_positions(m.source), _rest_positions(target)
    hips_s = m.body_source.hips
    move = m.scale * (src_pos[:, hips_s] - rest_s[hips_s]) @ m.world.T
    w, wt = m.world, m.world.T
    for j, joint in enumerate(target.joints):
        parent = np.eye(3) if joint.parent < 0 else glob[:, joint.parent]
        if j in m.sources:
            glob[:, j] = w @ _blend(src_glob, *m.sources[j]) @ wt @ m.align[j]
        else:
            glob[:, j] = parent
        rot = [k for k, c in enumerate(joint.channels) if c.endswith("rotation")]
        local = np.swapaxes(parent, -1, -2) @ glob[:, j]
        axes = "".join(joint.channels[k][0] for k in rot)
        cols = starts[j] + np.array(rot, dtype=np.int64)
        values[:, cols] = kinematics.matrices_to_channels(local, axes)
        if len(rot) < 3:  # what the joint's channels can express decides its children's frame
            glob[:, j] = parent @ kinematics.euler_matrices(axes, values[:, cols])
        for k, c in enumerate(joint.channels):
            if c.endswith("position"):
                axis = "XYZ".index(c[0])
                values[:, starts[j] + k] = (
                    rest_t[0, axis] + move[:, axis] if j == 0 else joint.offset[axis]
                )
    return target.with_values(values, motion.frame_time)


def retarget(
    motion: Clip,
    target: Clip,
    name_map: Mapping[str, str | None] | None = None,
    *,
    up: str | np.ndarray | None = None,
    target_path: str | os.PathLike | None = None,
    map_path: str | os.PathLike | None = None,
) -> Clip:
    """``motion`` (a clip on its own skeleton) on ``target``'s skeleton, same frame time
    (:func:`match`, then :meth:`Matching.apply`)."""
    return match(motion, target, name_map, up=up, target_path=target_path, map_path=map_path).apply(
        motion
    )


# ----------------------------------------------------------------------------- report


def _bones(chain_t: Chain, chain_s: Chain) -> list[tuple[str, tuple, tuple]]:
    """The chain's bones present in both: (label, target (from, to), source (from, to)); ``to``
    None means the mean of the joint's children (the last bone)."""
    common = [r for r, k in chain_t.landmarks if k is not None and chain_s.node(r) is not None]
    out = [
        (f"{a} → {b}", (chain_t.node(a), chain_t.node(b)), (chain_s.node(a), chain_s.node(b)))
        for a, b in zip(common, common[1:])
    ]
    if chain_t.tail is not None and chain_s.tail is not None:
        last = common[-1]
        out.append((f"{last} → end", (chain_t.node(last), None), (chain_s.node(last), None)))
    return out


def _directions(clip: Clip, pos: np.ndarray, a: int, b: int | None) -> np.ndarray:
    if b is None:
        end = pos[:, _ends(clip, a)].mean(axis=1)
    else:
        end = pos[:, b]
    return end - pos[:, a]


def bone_errors(m: Matching, motion: Clip, out: Clip) -> dict[str, dict[str, float]]:
    """Per chain, per bone: the mean angle (degrees, over frames) between the target bone's
    direction and the source bone's turned into the target's world."""
    sp, tp = kinematics.positions(motion), kinematics.positions(out)
    result = {}
    for name, tc in m.body_target.chains.items():
        sc = m.body_source.chains.get(name)
        if sc is None:
            continue
        bones = {}
        for label, (ta, tb), (sa, sb) in _bones(tc, sc):
            u = _directions(out, tp, ta, tb)
            v = _directions(motion, sp, sa, sb) @ m.world.T
            nu, nv = np.linalg.norm(u, axis=-1), np.linalg.norm(v, axis=-1)
            if nu.min() < 1e-9 or nv.min() < 1e-9:
                continue
            cos = np.clip(np.sum(u * v, axis=-1) / (nu * nv), -1.0, 1.0)
            bones[label] = float(np.degrees(np.arccos(cos)).mean())
        result[name] = bones
    return result


def _report(m: Matching, motion: Clip, out: Clip) -> dict:
    joints = {}
    names = m.source.joint_names
    for k, joint in enumerate(m.target.joints):
        if joint.is_end_site:
            continue
        if k in m.sources:
            a, b, w = m.sources[k]
            src = (
                names[a]
                if a == b or w <= 0
                else (names[b] if w >= 1 else f"{names[a]}..{names[b]} ({w:.2f})")
            )
        else:
            src = None
        joints[joint.name] = {"source": src, "how": m.how.get(k, "follows its parent")}
    errors = bone_errors(m, motion, out)
    rest = m.source.with_values(np.zeros((1, m.source.num_channels)))
    at_rest = bone_errors(m, rest, m.apply(rest))
    chains = {}
    for name, tc in m.body_target.chains.items():
        sc = m.body_source.chains.get(name)
        bones = errors.get(name, {})
        chains[name] = {
            "target": {r: None if k is None else m.target.joints[k].name for r, k in tc.landmarks},
            "source": None
            if sc is None
            else {r: None if k is None else names[k] for r, k in sc.landmarks},
            "error_deg": float(np.mean(list(bones.values()))) if bones else None,
            "bones_deg": bones,
            "bones_at_rest_deg": at_rest.get(name, {}),
        }
    return {
        "target_up": _axis_name(m.body_target.up),
        "source_up": _axis_name(m.body_source.up),
        "target_forward": np.round(m.body_target.basis[:, 2], 4).tolist(),
        "scale": m.scale,
        "frames": int(motion.num_frames),
        "chains": chains,
        "joints": joints,
    }


def format_report(report: dict) -> list[str]:
    """A few lines for the terminal: up axes, and per chain its joints and error."""
    lines = [
        f"retargeting: target up {report['target_up']} (source {report['source_up']}), "
        f"root motion scaled {report['scale']:.2f}"
    ]
    for name, chain in report["chains"].items():
        pairs = [
            f"{t}←{chain['source'][r] if chain['source'] else '-'}"
            for r, t in chain["target"].items()
            if t is not None
        ]
        err = "-" if chain["error_deg"] is None else f"{chain['error_deg']:.1f}°"
        lines.append(f"  {name}: {', '.join(pairs)} (error {err})")
    follow = [n for n, j in report["joints"].items() if j["source"] is None]
    if follow:
        shown = ", ".join(follow[:8]) + (f" and {len(follow) - 8} more" if len(follow) > 8 else "")
        lines.append(f"  following their parent: {shown}")
    return lines
