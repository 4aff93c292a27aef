"""The rest alignment of retargeting: per target joint, the rotation ``B`` that turns its rest
bone directions onto the source joint's (so an A-pose target follows a T-pose source).

Directions come from the joint's matched children, the hips' and chest's two axes (along the spine,
right limb to left), and for a hand its digits, which are matched here by direction where their
names did not match them.
"""

from __future__ import annotations

import numpy as np

from gesture_jax import kinematics
from gesture_jax.retarget_body import Body, Tree, bone_ends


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


def _mean_child(tree: Tree, k: int) -> np.ndarray | None:
    """Where the bone from ``k`` points at rest: to the knuckle of its central digit where it
    has two or more (a hand's middle finger; metacarpals by the wrist do not count), else to the
    mean of its nearest nodes."""
    runs = _digits(tree, k)
    if len(runs) >= 2:
        dirs = [tree.rest[r[_knuckle(tree, k, r)]] - tree.rest[k] for r in runs]
        return dirs[_central(dirs)]
    kids = bone_ends(tree.clip, k)
    return None if not kids else tree.rest[kids].mean(axis=0) - tree.rest[k]


def _digits(tree: Tree, k: int) -> list[list[int]]:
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


def _knuckle(tree: Tree, k: int, run: list[int]) -> int:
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


def _fork_pairs(body_t: Body, body_s: Body, ts: Tree, ss: Tree, p_src, nexts) -> dict:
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


def _direct_pairs(ts: Tree, ss: Tree, sources, k: int, s: int, skip: set[int], end_sites=True):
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


def rest_alignments(
    body_t: Body, body_s: Body, ts: Tree, ss: Tree, sources, how, p_src, nexts, lasts, world
) -> dict[int, np.ndarray]:
    """Each matched target joint's rest alignment ``B``, parents first. ``sources`` and ``how``
    gain the digits matched by direction below each chain's last landmark (``lasts``: target
    node → source node); ``p_src`` gives the source rest point each target joint stands for and
    ``nexts`` the next matched joints along each chain."""
    forks = _fork_pairs(body_t, body_s, ts, ss, p_src, nexts)
    align = {}
    for k in range(len(ts.clip.joints)):  # parents first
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
    return align
