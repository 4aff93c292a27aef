"""The retargeting report: each target joint's source, the up axes, and per chain the angle
between each target bone and its source bone (what ``PREFIX.retarget.json`` holds and the CLI
prints).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from gesture_jax import kinematics
from gesture_jax.bvh import Clip
from gesture_jax.retarget_body import Chain, bone_ends
from gesture_jax.retarget_names import axis_name

if TYPE_CHECKING:
    from gesture_jax.retarget import Matching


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
        end = pos[:, bone_ends(clip, a)].mean(axis=1)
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


def matching_report(m: Matching, motion: Clip, out: Clip) -> dict:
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
        "target_up": axis_name(m.body_target.up),
        "source_up": axis_name(m.body_source.up),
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
