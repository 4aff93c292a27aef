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

This module holds the chain-to-chain matching and the transfer; the parts it uses live beside it:
:mod:`~gesture_jax.retarget_body` (finding the chains), :mod:`~gesture_jax.retarget_names` (names
as hints, the name map, ``--up``), :mod:`~gesture_jax.retarget_align` (the rest alignments ``B``)
and :mod:`~gesture_jax.retarget_report` (the report).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from gesture_jax import kinematics
from gesture_jax.bvh import Clip
from gesture_jax.errors import ConfigError
from gesture_jax.retarget_align import rest_alignments
from gesture_jax.retarget_body import ARM_ROLES as ARM_ROLES
from gesture_jax.retarget_body import LEG_ROLES as LEG_ROLES
from gesture_jax.retarget_body import MAX_COST as MAX_COST
from gesture_jax.retarget_body import Body, Tree, find_body, rest_positions
from gesture_jax.retarget_body import Chain as Chain
from gesture_jax.retarget_names import canonical_name, parse_up
from gesture_jax.retarget_names import read_name_map as read_name_map
from gesture_jax.retarget_report import bone_errors as bone_errors
from gesture_jax.retarget_report import format_report as format_report
from gesture_jax.retarget_report import matching_report


def _fractions(tree: Tree, nodes: list[int]) -> np.ndarray:
    arc = np.concatenate([[0.0], np.cumsum(tree.length[nodes[1:]])])
    return arc / arc[-1] if arc[-1] > 1e-9 else np.zeros_like(arc)


def _point(tree: Tree, nodes: list[int], x: float) -> np.ndarray:
    """The rest position at arc fraction ``x`` along ``nodes``."""
    c = _fractions(tree, nodes)
    i = int(np.clip(np.searchsorted(c, x, side="right") - 1, 0, len(nodes) - 2))
    span = c[i + 1] - c[i]
    w = 0.0 if span <= 1e-12 else (x - c[i]) / span
    return (1 - w) * tree.rest[nodes[i]] + w * tree.rest[nodes[i + 1]]


def _field(tree: Tree, nodes: list[int], y: float) -> tuple[int, int, float]:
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
        return matching_report(self, motion, self.apply(motion) if out is None else out)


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
    body_s = find_body(source, None, {}, "the source skeleton")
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
    body_t = find_body(target, up, pins, target_path)
    ts, ss = Tree(target), Tree(source)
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
    align = rest_alignments(body_t, body_s, ts, ss, sources, how, p_src, nexts, lasts, world)
    height_t, height_s = _hip_height(ts, body_t), _hip_height(ss, body_s)
    scale = float(height_t / height_s) if height_s > 1e-9 and height_t > 1e-9 else 1.0
    return Matching(source, target, body_s, body_t, sources, align, how, world, scale)


def _hip_height(tree: Tree, body: Body) -> float:
    """The hips' mean height above the two feet at rest, along the skeleton's up axis."""
    legs = ("left leg", "right leg")
    return np.mean(
        [(tree.rest[body.hips] - tree.rest[body.chains[c].node("foot")]) @ body.up for c in legs]
    )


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
    rest_s, rest_t = rest_positions(m.source), rest_positions(target)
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
    motion: Clip, target: Clip, name_map: Mapping[str, str | None] | None = None, **options
) -> Clip:
    """``motion`` (a clip on its own skeleton) on ``target``'s skeleton, same frame time:
    :func:`match` with the same arguments (``up``, ``target_path``, ``map_path``), then
    :meth:`Matching.apply`."""
    return match(motion, target, name_map, **options).apply(motion)
