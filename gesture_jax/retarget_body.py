"""A skeleton's body for retargeting: its arms, legs, spine and neck found from the hierarchy and
the rest geometry alone (see docs/retargeting.md), names only breaking ties.

:func:`find_body` is the structural half of :func:`gesture_jax.retarget.match`: the two hands and
two feet are the four leaves farthest apart along the tree, the chest is where the arms meet and
the hips where the legs meet, and each limb is split into its bones by a bone-length prior.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np

from gesture_jax.bvh import Clip
from gesture_jax.errors import BvhError
from gesture_jax.retarget_names import name_parts, name_roles

ARM_ROLES = ("collar", "upper arm", "forearm", "hand")
LEG_ROLES = ("hip", "upper leg", "lower leg", "foot")


def rest_positions(clip: Clip) -> np.ndarray:
    """Node positions (N, 3) with every rotation zero and translations at the OFFSETs."""
    rest = np.zeros((len(clip.joints), 3))
    for j, joint in enumerate(clip.joints):
        rest[j] = joint.offset + (rest[joint.parent] if joint.parent >= 0 else 0.0)
    return rest


def bone_ends(clip: Clip, k: int) -> list[int]:
    """The nearest nodes below ``k`` that lie away from it at rest (through zero-length bones):
    where the bone from ``k`` points (the mean of these)."""
    rest = rest_positions(clip)
    children = [c for c, j in enumerate(clip.joints) if j.parent == k]
    out = []
    while children:
        c = children.pop()
        if np.linalg.norm(rest[c] - rest[k]) > 1e-9:
            out.append(c)
        else:
            children.extend(i for i, j in enumerate(clip.joints) if j.parent == c)
    return sorted(out)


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


class Tree:
    def __init__(self, clip: Clip):
        self.clip = clip
        self.parents = [j.parent for j in clip.joints]
        self.children: list[list[int]] = [[] for _ in clip.joints]
        for k, p in enumerate(self.parents):
            if p >= 0:
                self.children[p].append(k)
        self.rest = rest_positions(clip)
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


def _split_limb(tree: Tree, path: list[int], roles: tuple[str, ...], pins: dict[int, str]):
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
    names = [name_roles(tree.name(k)) for k in path]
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


def find_body(
    clip: Clip,
    up: np.ndarray | None,
    pins: dict[int, tuple[str, str]],
    path: str | os.PathLike | None,
) -> Body:
    """The chains of ``clip``; ``pins`` maps nodes to (chain, role) a name map fixed."""
    tree = Tree(clip)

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
        named = [name_parts(tree.name(k))[0] for k in nodes[1:]]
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
