"""The motion half of the synthetic corpus (:mod:`gesture_jax.synthetic`): its 64-node skeleton
and the BVH channel values drawn from an utterance's latent plan
(:mod:`gesture_jax.synthetic_speech`), never from the audio.
"""

from __future__ import annotations

import numpy as np

from gesture_jax import bvh
from gesture_jax.framerate import FPS
from gesture_jax.synthetic_speech import Plan, sines

HIP_HEIGHT = 95.0  # cm above the ground: the root OFFSET and (about) its Yposition channel
ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
JOINT_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")


# Finger segments (x along the left hand; mirrored for the right), the last one is the End Site.
_FINGERS = (
    ("Thumb", ((2.5, -1.0, 2.5), (3.0, -0.3, 1.2), (2.5, 0.0, 0.8), (2.2, 0.0, 0.5))),
    ("Index", ((9.5, 0.0, 2.2), (4.0, 0.0, 0.0), (2.5, 0.0, 0.0), (2.0, 0.0, 0.0))),
    ("Middle", ((9.5, 0.0, 0.3), (4.5, 0.0, 0.0), (3.0, 0.0, 0.0), (2.2, 0.0, 0.0))),
    ("Ring", ((9.0, 0.0, -1.7), (4.0, 0.0, 0.0), (2.8, 0.0, 0.0), (2.0, 0.0, 0.0))),
    ("Pinky", ((8.3, 0.0, -3.6), (3.2, 0.0, 0.0), (2.2, 0.0, 0.0), (1.8, 0.0, 0.0))),
)
_SIDES = (("Left", 1.0), ("Right", -1.0))  # mirror sign of X offsets and of Z/Y rotations


def _skeleton_spec() -> list[tuple[str, str | None, tuple[float, float, float]]]:
    """(name, parent, offset cm) in BVH file order; names ending in ``_End`` are End Sites."""
    spec = [
        ("Hips", None, (0.0, HIP_HEIGHT, 0.0)),
        ("Spine", "Hips", (0.0, 8.0, -1.0)),
        ("Spine1", "Spine", (0.0, 10.0, 0.0)),
        ("Spine2", "Spine1", (0.0, 10.0, 0.0)),
        ("Spine3", "Spine2", (0.0, 11.0, 0.0)),
        ("Neck", "Spine3", (0.0, 12.0, 1.0)),
        ("Head", "Neck", (0.0, 9.0, 1.0)),
        ("Head_End", "Head", (0.0, 15.0, 1.0)),
    ]
    for side, m in _SIDES:
        spec += [
            (f"{side}Shoulder", "Spine3", (3.5 * m, 9.0, 0.0)),
            (f"{side}Arm", f"{side}Shoulder", (14.0 * m, 0.0, 0.0)),
            (f"{side}ForeArm", f"{side}Arm", (28.0 * m, 0.0, 0.0)),
            (f"{side}Hand", f"{side}ForeArm", (25.0 * m, 0.0, 0.0)),
        ]
        for finger, segments in _FINGERS:
            parent = f"{side}Hand"
            for i, (x, y, z) in enumerate(segments, start=1):
                name = f"{parent}_End" if i == len(segments) else f"{side}Hand{finger}{i}"
                spec.append((name, parent, (x * m, y, z)))
                parent = name
    for side, m in _SIDES:
        spec += [
            (f"{side}UpLeg", "Hips", (9.0 * m, -5.0, 0.0)),
            (f"{side}Leg", f"{side}UpLeg", (0.0, -42.0, 0.0)),
            (f"{side}Foot", f"{side}Leg", (0.0, -40.0, 0.0)),
            (f"{side}Foot_End", f"{side}Foot", (0.0, -7.0, 14.0)),
        ]
    return spec


def corpus_joints() -> tuple[bvh.Joint, ...]:
    spec = _skeleton_spec()
    index = {name: i for i, (name, _, _) in enumerate(spec)}
    joints = []
    for name, parent, offset in spec:
        end = name.endswith("_End")
        channels = () if end else ROOT_CHANNELS if parent is None else JOINT_CHANNELS
        joints.append(
            bvh.Joint(
                name=name,
                parent=-1 if parent is None else index[parent],
                offset=np.array(offset, dtype=np.float64),
                channels=channels,
                is_end_site=end,
            )
        )
    return tuple(joints)


def skeleton() -> bvh.Clip:
    """The corpus skeleton as a one-frame clip in its T-pose (zero rotations, hips at 95 cm), 20
    fps."""
    joints = corpus_joints()
    values = np.zeros((1, sum(len(j.channels) for j in joints)))
    values[0, 1] = HIP_HEIGHT
    return bvh.Clip(joints=joints, frame_time=1.0 / FPS, values=values)


def _bumps(t: np.ndarray, centres: np.ndarray, heights: np.ndarray, width: float) -> np.ndarray:
    """(T,) sum of Gaussian bumps."""
    return (heights * np.exp(-0.5 * ((t[:, None] - centres) / width) ** 2)).sum(axis=1)


def draw_motion(
    rng: np.random.Generator,
    plan: Plan,
    joints: tuple[bvh.Joint, ...],
    frames: int,
    fps: float,
    audible_only: bool = False,
    unheard_rng: np.random.Generator | None = None,
    style_rng: np.random.Generator | None = None,
) -> np.ndarray:
    """(frames, C) BVH channel values (cm, degrees) driven by the plan's latent controls.

    ``audible_only`` (the plan oracle) makes the same draws but leaves out the parts that the
    speech does not determine: gesticulation paths, idle sway of spine and arms, head and root
    drift, and the small noise on every joint. ``unheard_rng`` (a re-draw,
    :func:`gesture_jax.synthetic.redraws`) takes those parts from its own draws; ``rng`` still
    makes every draw, so the rest is the same. ``style_rng`` likewise takes the per-utterance
    style constants (amplitude factor, the other hand's weight, how far the gestures lead the
    syllables, rest and lift angles): the speech does not reveal them either, but the plan oracle
    and a plain re-draw keep them.
    """
    unheard = 0.0 if audible_only else 1.0
    t = np.arange(frames) / fps

    def style(low: float, high: float) -> float:
        own = rng.uniform(low, high)
        return own if style_rng is None else style_rng.uniform(low, high)

    def unheard_sines(channels: int, fmin: float, fmax: float) -> np.ndarray:
        own = sines(rng, t, channels, fmin, fmax)
        return own if unheard_rng is None else sines(unheard_rng, t, channels, fmin, fmax)

    columns = {}
    for joint in joints:
        for channel in joint.channels:
            columns[joint.name, channel] = len(columns)
    values = np.zeros((frames, len(columns)))

    def add(name: str, channel: str, series: np.ndarray | float) -> None:
        values[:, columns[name, channel]] += series

    # per-utterance style
    amp = style(0.7, 1.2) * (0.75 + 0.5 * plan.arousal)
    dominant = (
        "Left" if plan.f0_base > 148.0 else "Right"
    )  # audible: high voices gesture left-handed
    weight = {side: 1.0 if side == dominant else style(0.6, 0.9) for side, _ in _SIDES}
    lead = style(0.2, 0.4)
    beat_lead = style(0.05, 0.12)

    # latent control signals at the motion frame times
    tau = 0.45
    lift = np.zeros(frames)
    for (s, e), g in zip(plan.phrases, plan.phrase_gain):
        lift += g * 0.5 * (np.tanh((t - s + lead) / tau) - np.tanh((t - e + lead) / tau))
    lift = np.clip(lift, 0.0, 1.0)
    strength = np.where(plan.stressed, 1.0, 0.35) * plan.gain / plan.gain.max()
    beats = _bumps(t, plan.nucleus - beat_lead, strength, 0.07)
    flicks = _bumps(t, plan.nucleus - beat_lead + 0.04, strength, 0.08)
    nods = _bumps(t, plan.nucleus - 0.1, plan.accent / plan.f0_base, 0.12)
    energy = _bumps(t, plan.nucleus - lead, plan.gain, 0.12)
    energy = (
        np.clip(energy / max(energy.max(), 1e-9), 0.0, 1.0) * lift
    )  # loudness, led like the lift
    idle = 1.0 - 0.7 * lift

    values += unheard * 0.3 * unheard_sines(values.shape[1], 0.2, 1.5)  # small noise everywhere
    for side, m in _SIDES:
        w = weight[side] * amp
        gest = unheard * 0.4 * unheard_sines(4, 0.5, 1.5) * energy[:, None] * w
        sway = unheard * unheard_sines(2, 0.08, 0.3) * idle[:, None]
        rest_down = style(73.0, 77.0)
        add(f"{side}Shoulder", "Zrotation", m * (style(-1.0, 1.0) + 4.0 * w * lift))
        add(
            f"{side}Arm",
            "Zrotation",
            m * (-rest_down + style(22.0, 30.0) * w * lift + 15.0 * gest[:, 0] + 2.0 * sway[:, 0]),
        )
        add(
            f"{side}Arm",
            "Yrotation",
            -m
            * (
                style(8.0, 12.0)
                + style(22.0, 30.0) * w * lift
                + 15.0 * gest[:, 1]
                + 2.0 * sway[:, 1]
            ),
        )
        add(f"{side}Arm", "Xrotation", 6.0 * gest[:, 2])
        add(
            f"{side}ForeArm",
            "Yrotation",
            -m
            * (
                style(15.0, 20.0)
                + style(40.0, 50.0) * w * lift
                + style(40.0, 50.0) * w * beats
                + 15.0 * gest[:, 3]
            ),
        )
        add(f"{side}ForeArm", "Xrotation", style(-4.0, 4.0) + 5.0 * gest[:, 2])
        add(
            f"{side}Hand",
            "Zrotation",
            m * (style(-3.0, 3.0) + style(20.0, 30.0) * w * flicks),
        )
        curl = style(10.0, 25.0) - 10.0 * lift * w
        for finger, segments in _FINGERS:
            for i in range(1, len(segments)):
                add(
                    f"{side}Hand{finger}{i}",
                    "Zrotation",
                    -m * curl * (0.5 if finger == "Thumb" else 1.0),
                )
    spine = unheard * unheard_sines(3, 0.08, 0.3)
    twist = 1.0 if dominant == "Right" else -1.0
    for name, share in (("Spine", 0.4), ("Spine1", 0.3), ("Spine2", 0.3)):
        add(name, "Zrotation", share * 3.0 * spine[:, 0] * idle)
        add(name, "Yrotation", share * (3.0 * spine[:, 1] * idle - 6.0 * twist * amp * lift))
        add(name, "Xrotation", share * (2.0 * spine[:, 2] + 4.0 * amp * lift))
    head = unheard * unheard_sines(3, 0.1, 0.5)
    add("Neck", "Xrotation", style(-3.0, 3.0) + 0.3 * style(4.0, 8.0) * amp * nods)
    add(
        "Head",
        "Xrotation",
        style(-3.0, 5.0) + style(8.0, 16.0) * amp * nods + 2.0 * head[:, 0],
    )
    add("Head", "Yrotation", 4.0 * head[:, 1])
    add("Head", "Zrotation", 2.0 * head[:, 2])
    for side, _ in _SIDES:  # legs stay (almost) put: undo most of the noise
        for name in (f"{side}UpLeg", f"{side}Leg", f"{side}Foot"):
            for channel in JOINT_CHANNELS:
                values[:, columns[name, channel]] *= 0.3
    root = unheard * unheard_sines(6, 0.05, 0.25)
    values[:, 0:6] = root * np.array([0.4, 0.2, 0.4, 0.2, 0.2, 0.3])  # sway, feet (nearly) planted
    values[:, 1] += HIP_HEIGHT
    return values
