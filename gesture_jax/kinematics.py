"""Forward kinematics (vectorised over frames) and its inverse, positions → BVH rotations.

Conventions (those of the BVH format and of the authors' code):

- a joint's local rotation is the product of its per-axis rotations in channel order, intrinsic:
  channels ``Zrotation Xrotation Yrotation`` give ``R = Rz · Rx · Ry`` (angles in degrees);
- ``global = parent_global · local`` and ``pos = parent_pos + parent_global · translation``;
- a joint's translation is its OFFSET, except that position channels, where a joint has them,
  *replace* the matching OFFSET component (the channels hold the joint's local translation).
  This is how Blender and pymo read a root with position channels — e.g. the ZEGGS root has
  OFFSET y = 87.04 and Yposition ≈ 87.3, so adding them would put the hips 174 cm up — and how
  MotionBuilder's all-joints-6-channel exports (position channels = offsets) must be read;
- with ``root_translation=False`` the root's position channels are ignored (the root stays at
  its OFFSET, as the authors fixed it) while its rotation is still applied.

Positions cover every node, End Sites included, in file order: (T, J, 3) float64.
"""

from __future__ import annotations

import numpy as np

from gesture_jax.bvh import Clip

_AXIS = {"X": 0, "Y": 1, "Z": 2}
_CHUNK = 8192  # frames per FK pass: bounds the (frames, joints, 3, 3) working memory


def axis_rotations(axis: str, degrees: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) about the coordinate axis ``"X"``, ``"Y"`` or ``"Z"``."""
    a = np.deg2rad(np.asarray(degrees, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][_AXIS[axis]]  # the rotated plane, right-handed
    out = np.zeros(a.shape + (3, 3))
    out[..., _AXIS[axis], _AXIS[axis]] = 1.0
    out[..., i, i], out[..., j, j] = c, c
    out[..., i, j], out[..., j, i] = -s, s
    return out


def euler_matrices(axes: str, degrees: np.ndarray) -> np.ndarray:
    """Intrinsic product ``R_axes[0] · R_axes[1] · …`` for angles ``degrees`` (T, len(axes))."""
    degrees = np.asarray(degrees, dtype=np.float64)
    out = np.broadcast_to(np.eye(3), degrees.shape[:-1] + (3, 3)).copy()
    for k, axis in enumerate(axes):
        out = out @ axis_rotations(axis, degrees[..., k])
    return out


def _channel_layout(joint) -> tuple[list[tuple[int, int]], list[int], str]:
    """(column, axis) of each position channel, columns of rotation channels, rotation axes."""
    pos = [(k, _AXIS[c[0]]) for k, c in enumerate(joint.channels) if c.endswith("position")]
    rot = [k for k, c in enumerate(joint.channels) if c.endswith("rotation")]
    return pos, rot, "".join(joint.channels[k][0] for k in rot)


def _check_order(clip: Clip) -> None:
    for i, joint in enumerate(clip.joints):
        if not -1 <= joint.parent < i:
            raise ValueError(f"joint {i} {joint.name!r}: parent {joint.parent} must come before it")


def _forward_chunk(
    clip: Clip, values: np.ndarray, root_translation: bool
) -> tuple[np.ndarray, np.ndarray]:
    t = values.shape[0]
    starts = clip.channel_starts
    glob = np.empty((t, len(clip.joints), 3, 3))
    pos = np.empty((t, len(clip.joints), 3))
    for j, joint in enumerate(clip.joints):
        pos_ch, rot_ch, axes = _channel_layout(joint)
        trans = np.broadcast_to(np.asarray(joint.offset, dtype=np.float64), (t, 3)).copy()
        if joint.parent >= 0 or root_translation:
            for k, axis in pos_ch:
                trans[:, axis] = values[:, starts[j] + k]
        local = euler_matrices(axes, values[:, starts[j] + np.array(rot_ch, dtype=np.int64)])
        if joint.parent < 0:
            pos[:, j], glob[:, j] = trans, local
        else:
            pg = glob[:, joint.parent]
            pos[:, j] = pos[:, joint.parent] + np.einsum("tij,tj->ti", pg, trans)
            glob[:, j] = pg @ local
    return pos, glob


def positions(clip: Clip, root_translation: bool = True) -> np.ndarray:
    """Global positions (T, J, 3) float64 of every joint and End Site, in file order."""
    _check_order(clip)
    chunks = [
        _forward_chunk(clip, clip.values[s : s + _CHUNK], root_translation)[0]
        for s in range(0, clip.num_frames, _CHUNK)
    ]
    if not chunks:
        return np.zeros((0, len(clip.joints), 3))
    return np.concatenate(chunks, axis=0)


def global_rotations(clip: Clip) -> np.ndarray:
    """Global rotation matrices (T, J, 3, 3) of every joint and End Site, in file order."""
    _check_order(clip)
    return _forward_chunk(clip, clip.values, True)[1]


def kabsch(rest: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rotations G (T, 3, 3) minimising Σ_c |G·rest_c − target_c|² (rest (C,3), target (T,C,3))."""
    h = np.einsum("ci,tcj->tij", rest, target)
    u, _, vt = np.linalg.svd(h)
    v = np.swapaxes(vt, -1, -2)
    d = np.sign(np.linalg.det(v @ np.swapaxes(u, -1, -2)))
    d[d == 0] = 1.0
    fix = np.ones(h.shape[:-1])
    fix[:, 2] = d
    return (v * fix[:, None, :]) @ np.swapaxes(u, -1, -2)


def swing(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimal rotations (T, 3, 3) turning direction a (T, 3) onto direction b (T, 3).

    Where b is degenerate (zero length) the rotation is the identity; where a and b are opposite
    it is a half turn about an axis perpendicular to a.
    """
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    nb = np.linalg.norm(b, axis=-1, keepdims=True)
    b = np.where(nb > 1e-12, b / np.where(nb > 1e-12, nb, 1.0), a)
    v = np.cross(a, b)
    c = np.einsum("ti,ti->t", a, b)
    k = np.zeros(v.shape + (3,))  # cross-product matrices [v]x
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    opposite = c < -1.0 + 1e-9
    scale = 1.0 / np.where(opposite, 1.0, 1.0 + c)
    out = np.eye(3) + k + (k @ k) * scale[:, None, None]
    if np.any(opposite):
        ao = a[opposite]
        helper = np.eye(3)[np.argmin(np.abs(ao), axis=-1)]
        axis = np.cross(ao, helper)
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        out[opposite] = 2.0 * axis[:, :, None] * axis[:, None, :] - np.eye(3)
    return out


def matrices_to_channels(local: np.ndarray, axes: str) -> np.ndarray:
    """Euler angles (T, …, len(axes)) in degrees of rotation matrices (T, …, 3, 3), intrinsic
    order ``axes``, continuous over time (the first axis).

    Joints with fewer than three rotation channels keep the leading angles of the order completed
    with the missing axes (the best such joints can express).
    """
    if not axes:
        return np.zeros(local.shape[:-2] + (0,))
    if len(set(axes)) != len(axes):
        raise ValueError(f"rotation channels {axes} repeat an axis")
    order = axes + "".join(a for a in "XYZ" if a not in axes)
    angles = _euler_angles(_quaternions(local), order)[..., : len(axes)]
    return np.unwrap(angles, period=360.0, axis=0)


def _quaternions(m: np.ndarray) -> np.ndarray:
    """Unit quaternions (4, …) as (x, y, z, w) of rotation matrices (…, 3, 3).

    Of the four equivalent formulas each matrix takes the one with the largest pivot (Markley,
    "Unit Quaternion from Rotation Matrix", 2008), and the result is normalised: matrices
    rounded to float32 give the quaternion of a rotation within their rounding. (scipy's
    ``Rotation.from_matrix`` first replaces every matrix not orthogonal to 1e-12 by the nearest
    rotation, an SVD each: for the fit's float32 rotations, most of a live BVH fit's numpy time.)
    """
    e = lambda i, j: m[..., i, j]
    trace = e(0, 0) + e(1, 1) + e(2, 2)
    cases = np.stack(
        [
            [1 - trace + 2 * e(0, 0), e(1, 0) + e(0, 1), e(2, 0) + e(0, 2), e(2, 1) - e(1, 2)],
            [e(1, 0) + e(0, 1), 1 - trace + 2 * e(1, 1), e(2, 1) + e(1, 2), e(0, 2) - e(2, 0)],
            [e(2, 0) + e(0, 2), e(2, 1) + e(1, 2), 1 - trace + 2 * e(2, 2), e(1, 0) - e(0, 1)],
            [e(2, 1) - e(1, 2), e(0, 2) - e(2, 0), e(1, 0) - e(0, 1), 1 + trace],
        ]
    )  # (case, component, …)
    choice = np.argmax(np.stack([e(0, 0), e(1, 1), e(2, 2), trace]), axis=0)
    q = np.take_along_axis(cases, choice[None, None], axis=0)[0]
    return q / np.linalg.norm(q, axis=0)


def _euler_angles(q: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic Euler angles (…, 3) in degrees, each in [−180°, 180°), of unit quaternions
    (4, …) for an ``order`` of three distinct axes.

    The direct method of Bernardes and Viollet ("Quaternion to Euler angles conversion", 2022,
    as scipy's ``as_euler``): the first and third angles come from their half sum and half
    difference, each an atan2 of two quaternion components, so near gimbal lock the angle pair
    stays consistent with the rotation. At gimbal lock (the middle angle within 1e-7 rad of
    ±90°) the third angle is 0.
    """
    k, j, i = ("XYZ".index(a) for a in order)  # the extrinsic axes: the order reversed
    sign = (i - j) * (j - k) * (k - i) // 2  # +1 for a cyclic order, −1 otherwise
    w = q[3]
    a, b = w - q[j], q[i] + sign * q[k]
    c, d = q[j] + w, sign * q[k] - q[i]
    half_sum, half_diff = np.arctan2(b, a), np.arctan2(d, c)
    middle = 2 * np.arctan2(np.hypot(c, d), np.hypot(a, b))
    low, high = np.abs(middle) <= 1e-7, np.abs(middle - np.pi) <= 1e-7
    lock = np.where(low, 2 * half_sum, 2 * half_diff)
    first = sign * np.where(low | high, lock, half_sum + half_diff)
    third = np.where(low | high, 0.0, half_sum - half_diff)
    angles = np.stack([first, middle - np.pi / 2, third], axis=-1)
    return np.degrees((angles + np.pi) % (2 * np.pi) - np.pi)


def alignment_children(template: Clip) -> list[tuple[list[int], int | None]]:
    """Per joint, what :func:`solve_rotations` aligns it by: its children at a non-zero offset
    (none: it keeps its parent's global rotation) and, unless they span a plane (two or more,
    second singular value of their unit offsets above 0.05 × the first: the Kabsch rotation of
    all of them, ``None``), the index among them of the longest, which it swings onto."""
    offsets = template.offsets
    children = [[] for _ in template.joints]
    for j, joint in enumerate(template.joints):
        if joint.parent >= 0:
            children[joint.parent].append(j)
    plan = []
    for kids in children:
        kids = [c for c in kids if np.linalg.norm(offsets[c]) > 1e-6]
        if not kids:
            plan.append((kids, None))
            continue
        rest = offsets[kids]
        sv = np.linalg.svd(rest / np.linalg.norm(rest, axis=-1, keepdims=True), compute_uv=False)
        spans = len(kids) >= 2 and sv[1] > 0.05 * sv[0]
        plan.append((kids, None if spans else int(np.argmax(np.linalg.norm(rest, axis=-1)))))
    return plan


def solve_rotations(template: Clip, positions: np.ndarray, frame_time: float | None = None) -> Clip:
    """A clip on ``template``'s skeleton whose FK reproduces ``positions`` (T, J, 3) closely.

    Joints are solved parent first, each against where its parent actually landed, so errors do
    not pile up along chains:

    - root position channels (where present) take the root position;
    - other position channels take the exact local translation towards the target;
    - a joint with ≥ 2 non-collinear children (non-zero offsets) gets the least-squares global
      rotation (Kabsch/SVD) mapping its children's offsets onto their target offsets (a
      least-squares fit of the children's positions, so longer bones weigh more);
    - a joint with one child (or only collinear ones) gets the minimal rotation (swing) from the
      rest direction in the parent's frame to the target direction: twist about a bone cannot be
      seen in positions, so it is chosen as zero relative to the parent;
    - joints without children (or whose children sit at zero offset) get the identity.

    Local rotations become Euler angles in each joint's channel order (unwrapped over time), and
    each joint is solved against the FK of the angles already chosen for its ancestors, so what
    a BVH player shows is what was fit.
    Only the template's fixed bone lengths (and, for joints with fewer than three rotation
    channels, their missing axes) limit the fit: exact FK positions come back exactly.
    """
    p = np.asarray(positions, dtype=np.float64)
    nj = len(template.joints)
    if p.ndim != 3 or p.shape[1:] != (nj, 3):
        raise ValueError(f"positions must have shape (T, {nj}, 3) for this skeleton, got {p.shape}")
    _check_order(template)
    t = p.shape[0]
    starts = template.channel_starts
    offsets = template.offsets
    plan = alignment_children(template)
    values = np.zeros((t, template.num_channels))
    glob = np.empty((t, nj, 3, 3))
    pos = np.empty((t, nj, 3))
    eye = np.broadcast_to(np.eye(3), (t, 3, 3))
    for j, joint in enumerate(template.joints):
        pos_ch, rot_ch, axes = _channel_layout(joint)
        par = joint.parent
        pg = eye if par < 0 else glob[:, par]
        trans = np.broadcast_to(offsets[j], (t, 3)).copy()
        if pos_ch:
            wanted = p[:, j] if par < 0 else np.einsum("tji,tj->ti", pg, p[:, j] - pos[:, par])
            for k, axis in pos_ch:
                trans[:, axis] = values[:, starts[j] + k] = wanted[:, axis]
        pos[:, j] = trans if par < 0 else pos[:, par] + np.einsum("tij,tj->ti", pg, trans)
        if not rot_ch:
            glob[:, j] = pg
            continue
        kids, c = plan[j]
        if not kids:
            target_glob = pg
        else:
            rest = offsets[kids]
            target = p[:, kids] - pos[:, j][:, None, :]
            if c is None:
                target_glob = kabsch(rest, target)
            else:
                rest_dir = np.einsum("tij,j->ti", pg, rest[c])
                target_glob = swing(rest_dir, target[:, c]) @ pg
        local = np.swapaxes(pg, -1, -2) @ target_glob
        angles = matrices_to_channels(local, axes)
        values[:, starts[j] + np.array(rot_ch, dtype=np.int64)] = angles
        glob[:, j] = pg @ euler_matrices(axes, angles)
    return template.with_values(values, frame_time)
