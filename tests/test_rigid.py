"""Rigid fit: JAX forward kinematics against numpy's, fidelity to rigid and non-rigid positions."""

from __future__ import annotations

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import subprocess_env
from scipy.spatial.transform import Rotation

from gesture_jax import (
    bvh,
    kinematics,
    rigid,
    rigid_bound,
    rigid_start,
    rigid_stream,
    rigid_tree,
    synthetic,
)
from gesture_jax.bvh import Clip, Joint


def _j(name, parent, offset, channels=(), end=False):
    return Joint(name, parent, np.asarray(offset, dtype=np.float64), tuple(channels), end)


def _mixed_skeleton() -> Clip:
    """Every channel layout the fit must handle: root XYZ positions + XYZ rotations, ZXY and YZX
    joints, a 6-channel joint below the root, a joint with one rotation channel, End Sites."""
    rot = lambda axes: tuple(f"{a}rotation" for a in axes)
    pos = ("Xposition", "Yposition", "Zposition")
    joints = (
        _j("root", -1, [0, 90, 0], pos + rot("XYZ")),
        _j("spine", 0, [0, 12, 1], rot("ZXY")),
        _j("neck", 1, [0, 20, 0], pos + rot("YZX")),
        _j("head", 2, [0, 10, 2], rot("ZXY")),
        _j("head_End", 3, [0, 12, 0], end=True),
        _j("arm", 1, [15, 18, 0], rot("ZYX")),
        _j("elbow", 5, [28, 0, 0], rot("Z")),
        _j("hand", 6, [25, 0, 0], rot("XZY")),
        _j("finger", 7, [8, 0, 2], rot("YXZ")),
        _j("finger_End", 8, [4, 0, 0], end=True),
        _j("thumb", 7, [3, -1, 4], rot("ZXY")),
        _j("thumb_End", 10, [3, 0, 1], end=True),
    )
    return Clip(joints, 0.05, np.zeros((1, sum(len(j.channels) for j in joints))))


def _random_motion(skeleton: Clip, frames: int, seed: int = 0) -> Clip:
    """Smooth random rotations (±60°) and root motion; other position channels at their OFFSET."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, frames)[:, None]
    values = np.zeros((frames, skeleton.num_channels))
    for j, joint in enumerate(skeleton.joints):
        for k, c in enumerate(joint.channels):
            col = skeleton.channel_starts[j] + k
            phase, amp = rng.uniform(0, 6.3), rng.uniform(10, 60)
            if c.endswith("rotation"):
                values[:, col] = amp * np.sin(2 * np.pi * t[:, 0] + phase)
            else:
                base = joint.offset["XYZ".index(c[0])]
                values[:, col] = base + (3.0 * np.sin(3 * t[:, 0] + phase) if j == 0 else 0.0)
    return skeleton.with_values(values)


def _stretch(positions: np.ndarray, parents: np.ndarray, seed: int) -> np.ndarray:
    """Positions whose bones are scaled by 0.85-1.15 (varying over time), plus 0.3 cm noise: what
    a network's output looks like to a fixed skeleton."""
    rng = np.random.default_rng(seed)
    t = np.arange(len(positions))[:, None]
    scale = rng.uniform(0.85, 1.15, len(parents)) + 0.05 * np.sin(
        0.2 * t + rng.uniform(0, 6, len(parents))
    )
    out = positions.copy()
    for j in range(1, len(parents)):
        bone = positions[:, j] - positions[:, parents[j]]
        out[:, j] = out[:, parents[j]] + scale[:, j, None] * bone
    return out + rng.normal(0.0, 0.3, out.shape)


@pytest.fixture(scope="module")
def utterance() -> Clip:
    """Two seconds of the synthetic corpus's motion at 20 fps (64 nodes)."""
    return synthetic.utterance(np.random.default_rng(4), 2.0, fps=20)[1]


def test_forward_equals_numpy_forward_kinematics(utterance):
    mixed = _random_motion(_mixed_skeleton(), 30)
    for clip in (utterance, mixed):
        jax_pos = np.asarray(rigid.forward(clip, jnp.asarray(clip.values, jnp.float32)))
        assert np.abs(jax_pos - kinematics.positions(clip)).max() < 1e-4  # cm


def test_forward_on_real_skeleton(real_data):
    clip = bvh.read(real_data / "067_Speech_2_x_1_0.bvh")
    clip = clip.with_values(clip.values[::40])
    jax_pos = np.asarray(rigid.forward(clip, jnp.asarray(clip.values, jnp.float32)))
    assert np.abs(jax_pos - kinematics.positions(clip)).max() < 1e-4


def test_forward_gradient_matches_finite_differences():
    clip = _random_motion(_mixed_skeleton(), 1)
    x0 = clip.values[0]
    direction = np.random.default_rng(1).normal(size=x0.shape)
    loss = lambda x: jnp.sum(rigid.forward(clip, x[None]) ** 2)
    grad = np.asarray(jax.grad(loss)(jnp.asarray(x0, jnp.float32)), np.float64)
    fk = lambda x: np.sum(kinematics.positions(clip.with_values(x[None])) ** 2)
    eps = 1e-4
    numeric = (fk(x0 + eps * direction) - fk(x0 - eps * direction)) / (2 * eps)
    assert grad @ direction == pytest.approx(numeric, rel=1e-3)


def test_fit_keeps_rigid_positions(utterance):
    """Positions a BVH can express come back (the smoothness term moves them by micrometres)."""
    target = kinematics.positions(utterance)
    clip = rigid.fit(utterance, target)
    distance = np.linalg.norm(kinematics.positions(clip) - target, axis=-1)
    assert distance.mean() < 0.01 and distance.max() < 0.1


def test_fit_beats_analytic_solve_and_file_reproduces_it(utterance, tmp_path):
    target = _stretch(kinematics.positions(utterance), utterance.parents, seed=2)
    analytic = kinematics.positions(kinematics.solve_rotations(utterance, target))
    clip = rigid.fit(utterance, target, 0.05)
    fitted = kinematics.positions(clip)
    error = lambda p: np.linalg.norm(p - target, axis=-1)
    assert error(fitted).mean() * 1.3 < error(analytic).mean()
    assert np.percentile(error(fitted), 95) < np.percentile(error(analytic), 95)
    bvh.write(clip, tmp_path / "rigid.bvh")
    from_file = kinematics.positions(bvh.read(tmp_path / "rigid.bvh"))
    assert np.abs(from_file - fitted.astype(np.float32)).max() < 1e-3  # cm
    assert clip.frame_time == 0.05 and clip.joints == utterance.joints


def test_fit_holds_bone_lengths_and_partial_joints():
    """Position channels below the root stay at the OFFSET, a one-channel joint keeps the analytic
    angle, and every bone keeps its length."""
    skeleton = _mixed_skeleton()
    truth = _random_motion(skeleton, 20, seed=3)
    target = _stretch(kinematics.positions(truth), skeleton.parents, seed=4)
    clip = rigid.fit(skeleton, target)
    analytic = kinematics.solve_rotations(skeleton, target)
    start = skeleton.channel_starts
    neck, elbow = skeleton.joint_index("neck"), skeleton.joint_index("elbow")
    np.testing.assert_allclose(clip.values[:, start[neck] : start[neck] + 3], [[0, 20, 0]] * 20)
    np.testing.assert_allclose(clip.values[:, start[elbow]], analytic.values[:, start[elbow]])
    pos = kinematics.positions(clip)
    lengths = np.linalg.norm(pos[:, 1:] - pos[:, skeleton.parents[1:]], axis=-1)
    bones = np.linalg.norm(skeleton.offsets[1:], axis=-1)
    np.testing.assert_allclose(lengths, np.broadcast_to(bones, lengths.shape), atol=1e-9)
    error = lambda p: np.linalg.norm(p - target, axis=-1).mean()
    assert error(pos) < error(kinematics.positions(analytic))


def test_smoothness_term_steadies_rotations(utterance):
    target = _stretch(kinematics.positions(utterance), utterance.parents, seed=5)
    roughness = lambda clip: np.abs(np.diff(clip.values[:, 3:], 2, axis=0)).mean()
    smooth = rigid.fit(utterance, target)
    free = rigid.fit(utterance, target, smoothness=0.0)
    assert roughness(smooth) < roughness(free)


@pytest.fixture(scope="module")
def stretched_mixed():
    """Non-rigid positions on the mixed skeleton (float32-representable, as a network gives
    them), their fit's gain (cm per cm) and coordinate scale (cm from the origin)."""
    skeleton = _mixed_skeleton()
    motion = _random_motion(skeleton, 57, seed=4)
    target = _stretch(kinematics.positions(motion), skeleton.parents, seed=5)
    target = target.astype(np.float32).astype(np.float64)
    scale = float(np.abs(target - target[0, 0]).max())
    return skeleton, target, rigid_bound.sensitivity(skeleton, target), scale


def _fk(skeleton, values):
    return kinematics.positions(skeleton.with_values(values))


@pytest.mark.parametrize("chunk, group", [(1, 1), (3, 4), (10, 1), (500, 1)])
def test_streaming_fit_equals_the_whole_clip_fit(chunk, group, stretched_mixed):
    """Pushed in any chunks, the windowed solves give the whole-clip fit: frame t depends only on
    frames t ± ITERATIONS. Solves padded to other lengths may round differently in float32:
    compared in forward kinematics within the bound for equal inputs."""
    skeleton, target, gain, scale = stretched_mixed
    expected = rigid.fit(skeleton, target).values
    stream = rigid_stream.StreamingFit(skeleton, group=group)
    parts = [stream.push(target[a : a + chunk]) for a in range(0, len(target), chunk)]
    given = sum(len(p) for p in parts)
    assert given <= len(target) - stream.lookahead
    parts.append(stream.flush())
    got = np.concatenate(parts)
    assert got.shape == expected.shape
    bound = rigid_bound.difference_bound(skeleton, gain, 0.0, scale)
    assert np.abs(_fk(skeleton, got) - _fk(skeleton, expected)).max() <= bound
    # angles continuous as the whole clip's: equal up to whole turns only where FK is
    assert np.abs(got - expected).max() < 180.0
    if chunk == 1:  # a frame comes out as soon as ITERATIONS frames after it are in
        assert given == len(target) - stream.lookahead
    assert stream.num_frames == 0  # flush started a new clip


def test_windows_of_many_streams_solved_together(stretched_mixed):
    """solve_windows: windows of several streams (different lengths, one ending) in one call
    give each stream's own fit."""
    skeleton, target, gain, scale = stretched_mixed
    fits = [rigid_stream.StreamingFit(skeleton, group=g) for g in (1, 4, 20)]
    motions = [target, target[::-1].copy(), target[5:40] + 3.0]
    got = [[] for _ in fits]
    for a in range(0, len(target), 7):
        windows = [
            f.prepare(m[a : a + 7], end=a + 7 >= len(m)) if a < len(m) else None
            for f, m in zip(fits, motions)
        ]
        ready = [(k, w) for k, w in enumerate(windows) if w is not None]
        for (k, w), values in zip(ready, rigid_stream.solve_windows([w for _, w in ready])):
            got[k].append(fits[k].finish(w, values))
    for m, parts in zip(motions, got):
        values = np.concatenate(parts)
        assert len(values) == len(m)
        expected = rigid.fit(skeleton, m).values
        bound = rigid_bound.difference_bound(skeleton, gain, 0.0, scale + 3.0)
        assert np.abs(_fk(skeleton, values) - _fk(skeleton, expected)).max() <= bound


def test_staircase_of_streams_in_chunks_of_one_and_three(stretched_mixed):
    """Streams pushing 1 and 3 frames per tick, and a clip shorter than ITERATIONS (its frames
    final only at its end), solved together in one call per tick: each gives its own whole-clip
    fit, the short one ending while the others go on."""
    skeleton, target, gain, _ = stretched_mixed
    short = target[20:24]
    assert len(short) < rigid.ITERATIONS
    clips = [(target, 1, 1), (target[::-1].copy(), 3, 2), (short, 1, 1)]
    fits = [rigid_stream.StreamingFit(skeleton, group=g) for _, _, g in clips]
    got = [[] for _ in fits]
    for tick in range(len(target)):
        work = []
        for k, ((clip, chunk, _), f) in enumerate(zip(clips, fits)):
            a = tick * chunk
            if a < len(clip):
                work.append((k, f.prepare(clip[a : a + chunk], end=a + chunk >= len(clip))))
        for (k, w), solved in zip(work, rigid_stream.solve_windows([w for _, w in work])):
            got[k].append(fits[k].finish(w, solved))
    assert sum(len(p) for p in got[2][:-1]) == 0  # nothing final before the short clip's end
    gains = [gain, gain, rigid_bound.sensitivity(skeleton, short)]
    for (clip, _, _), parts, g in zip(clips, got, gains):
        values = np.concatenate(parts)
        expected = rigid.fit(skeleton, clip).values
        assert values.shape == expected.shape
        span = float(np.abs(clip - clip[0, 0]).max())  # from the clip's origin
        bound = rigid_bound.difference_bound(skeleton, g, 0.0, span)
        assert np.abs(_fk(skeleton, values) - _fk(skeleton, expected)).max() <= bound
        assert np.abs(values - expected).max() < 180.0
    assert all(f.num_frames == 0 for f in fits)  # every clip ended: each started a new one


_CONCURRENT_FITS = """
import threading
import numpy as np
from gesture_jax import kinematics, rigid, rigid_stream, synthetic

rng = np.random.default_rng(0)  # the 64-node skeleton: big enough for XLA to split its work
clips = [synthetic.utterance(rng, 2.0, fps=20)[1] for _ in range(2)]
skeleton = clips[0].with_values(clips[0].values[:1])
motions = [kinematics.positions(c) + rng.normal(0.0, 0.3, (c.num_frames, 64, 3)) for c in clips]

def streamed(m):  # 2 frames per push, each push solved (analytic start and staircase)
    fit, out = rigid_stream.StreamingFit(skeleton), []
    for a in range(0, len(m), 2):
        window = fit.prepare(m[a : a + 2], end=a + 2 >= len(m))
        out.append(fit.finish(window, rigid_stream.solve_windows([window])[0]))
    return np.concatenate(out)

jobs = [lambda: streamed(motions[0]), lambda: streamed(motions[1])]
jobs.append(lambda: rigid.fit(skeleton, motions[1]).values)
alone = [job() for job in jobs]
together = [[] for _ in jobs]
def run(k):
    for _ in range(4):
        together[k].append(jobs[k]())
threads = [threading.Thread(target=run, args=(k,), daemon=True) for k in range(len(jobs))]
for t in threads:
    t.start()
for t in threads:
    t.join(60)
assert not any(t.is_alive() for t in threads), "concurrent fits never finished"
assert all(np.array_equal(v, a) for a, runs in zip(alone, together) for v in runs)
print("ok")
"""


def test_fits_in_two_threads_at_once_finish_and_agree():
    """Two streaming fits (analytic starts and staircases) and an offline fit, each in its own
    thread, run at once without deadlocking XLA's thread pool (rigid._iterate) and give what
    each gives alone, bit for bit. In a subprocess: a deadlock is a timeout there, not a hung
    suite."""
    proc = subprocess.run(
        [sys.executable, "-c", _CONCURRENT_FITS],
        capture_output=True,
        text=True,
        timeout=300,
        env=subprocess_env(),
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().endswith("ok")


def test_fit_is_continuous_in_its_input(stretched_mixed):
    """Inputs one float32 rounding apart (as streamed and offline network outputs are) give fits
    within the derived bound: no accept/reject step turns 1e-5 cm into a jump."""
    skeleton, target, gain, scale = stretched_mixed
    rng = np.random.default_rng(3)
    delta = scale * rigid_bound.F32_UNIT_ROUNDOFF
    moved = target + delta * rng.choice([-1.0, 1.0], target.shape)
    a, b = rigid.fit(skeleton, target).values, rigid.fit(skeleton, moved).values
    bound = rigid_bound.difference_bound(skeleton, gain, delta, scale)
    assert np.abs(_fk(skeleton, a) - _fk(skeleton, b)).max() <= bound
    assert bound < 0.05  # cm: the bound is tight enough to matter (a frame of motion is ~1 cm)


def test_start_in_jax_equals_the_analytic_solve(utterance):
    """rigid_start.analytic_start (what the gain differentiates) is kinematics.solve_rotations:
    local rotations as the fit starts from them, on every channel layout (a one-channel joint, a
    6-channel joint below the root) and on the corpus skeleton; and one- and two-channel joints
    keep what matrices_to_channels gives them."""
    mixed = _mixed_skeleton()
    cases = [
        (mixed, _stretch(kinematics.positions(_random_motion(mixed, 12, 3)), mixed.parents, 1))
    ]
    cases.append((utterance, _stretch(kinematics.positions(utterance), utterance.parents, 2)))
    for skeleton, target in cases:
        with rigid_start.float64():
            local, root = rigid_start.analytic_start(skeleton, jnp.asarray(target))
        init = kinematics.solve_rotations(skeleton, target)
        for j, joint in enumerate(skeleton.joints):
            cols = [k for k, c in enumerate(joint.channels) if c.endswith("rotation")]
            angles = init.values[:, skeleton.channel_starts[j] + np.array(cols, int)]
            axes = "".join(joint.channels[k][0] for k in cols)
            expected = kinematics.euler_matrices(axes, angles)
            np.testing.assert_allclose(np.asarray(local[:, j]), expected, rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(root), init.values[:, :3], rtol=0, atol=1e-9)
    rotations = Rotation.random(20, random_state=1).as_matrix()
    for axes in ("X", "Y", "Z", "XY", "YX", "XZ", "ZX", "YZ", "ZY"):
        kept = kinematics.euler_matrices(axes, kinematics.matrices_to_channels(rotations, axes))
        with rigid_start.float64():
            got = np.asarray(rigid_start._expressible(jnp.asarray(rotations), axes))
        np.testing.assert_allclose(got, kept, rtol=0, atol=1e-12)


def _fit64(skeleton, targets, origin):
    """FK (K, T, N, 3) of the float64 fits (rigid_bound's exact-arithmetic stand-in) of K clips
    (K, T, N, 3), solved together as independent windows."""
    k, t = targets.shape[:2]
    flat = targets.reshape(k * t, -1, 3)
    weights = np.zeros((k * t, 2))
    weights[1:, 0] = weights[:-1, 1] = 1.0
    ends = np.arange(t, k * t, t)
    weights[ends, 0] = weights[ends - 1, 1] = 0.0
    structure = rigid._structure(skeleton)
    with rigid_start.float64():
        local, root = rigid_start.analytic_start(skeleton, jnp.asarray(flat))
        local, root = rigid._solve(
            structure,
            jnp.asarray(skeleton.offsets),
            local,
            root - origin,
            jnp.asarray(flat - origin),
            jnp.asarray(weights),
            jnp.full((len(structure.free),), rigid.SMOOTHNESS, jnp.float64),
            iterations=rigid.ITERATIONS,
        )
        fk = rigid_bound._forward(skeleton, local, root + origin)
    return np.asarray(fk).reshape(targets.shape)


@pytest.fixture(scope="module")
def short_mixed():
    """16 frames of non-rigid positions on the mixed skeleton (more than 2 · ITERATIONS + 1, so
    the gain's tangents each perturb two frames at once), the fit's row sums, and the brute-force
    Jacobians (outputs × inputs) by central differences of steps h and 2h of every input
    coordinate on its own, with the unperturbed float64 fit's FK (one batch of float64 fits)."""
    skeleton = _mixed_skeleton()
    target = _stretch(
        kinematics.positions(_random_motion(skeleton, 16, seed=4)), skeleton.parents, 5
    )
    target = target.astype(np.float32).astype(np.float64)
    eye = np.eye(target.size).reshape(-1, *target.shape)
    h = 1e-4
    batch = [target + h * eye, target - h * eye, target + 2 * h * eye, target - 2 * h * eye]
    moved = _fit64(skeleton, np.concatenate([*batch, target[None]]), target[0, 0])
    base = moved[-1]
    a, b, c, d = np.split(moved[:-1].reshape(4 * len(eye), -1), 4)
    jac = {h: (a - b).T / (2 * h), 2 * h: (c - d).T / (4 * h)}
    return skeleton, target, rigid_bound.row_sums(skeleton, target)[0], jac, base


def test_gain_is_the_norm_of_the_brute_force_jacobian(short_mixed):
    """The row sums equal those of the Jacobian by central differences of every input coordinate
    on its own (float64 fits), within the differences' own error: |D(h) − D(2h)| (three times
    their h² term) plus float64 rounding (ε |FK| / h per entry). A bug in the colouring (frames
    r, r + 13, … perturbed together) or in the analytic start's part would be O(1) off."""
    skeleton, target, rows, jac, base = short_mixed
    t, n = target.shape[:2]
    (h, d_h), (_, d_2h) = sorted(jac.items())
    rounding = np.finfo(np.float64).eps * np.abs(base).max() / h * d_h.shape[1]
    tolerance = np.abs(d_h - d_2h).sum(1) + rounding
    assert np.all(np.abs(rows.ravel() - np.abs(d_h).sum(1)) <= tolerance)
    apart = np.abs(np.subtract.outer(np.arange(t), np.arange(t))) > rigid.ITERATIONS
    coupling = np.abs(d_h).reshape(t, n * 3, t, n * 3).sum((1, 3))
    assert np.all(coupling[apart] == 0.0)  # frames further apart than ITERATIONS: independent


def test_gain_bounds_random_probes(short_mixed):
    """Random ±d probes of the float32 fit (what the gain used to be sampled from) stay within
    difference_bound of the gain: first order in d, with both fits' modelled rounding."""
    skeleton, target, rows, _, _ = short_mixed
    gain = float(rows.max())
    scale = float(np.abs(target - target[0, 0]).max())
    d = 1e-3
    base = kinematics.positions(rigid.fit(skeleton, target))
    rng = np.random.default_rng(0)
    for _ in range(4):
        probe = target + d * rng.choice([-1.0, 1.0], target.shape)
        moved = kinematics.positions(rigid.fit(skeleton, probe))
        assert np.abs(moved - base).max() <= rigid_bound.difference_bound(skeleton, gain, d, scale)


def test_float32_fit_within_its_modelled_rounding(short_mixed):
    """difference_bound's rounding model for one fit: the float32 fit is within G · ρ of the
    float64 one (ρ: rigid_bound.rounding_shift)."""
    skeleton, target, rows, _, exact = short_mixed
    scale = float(np.abs(target - target[0, 0]).max())
    fitted = kinematics.positions(rigid.fit(skeleton, target))
    shift = rigid_bound.rounding_shift(skeleton, scale)
    assert np.abs(fitted - exact).max() <= float(rows.max()) * shift


def test_jacobian_through_onto_by_differences():
    """With ``onto``, each frame's Jacobian of FK(onto(·)) is taken by central differences: for
    the identity it equals the exact one within its estimated error plus float64 rounding
    (ε |FK| / h per entry, for both steps)."""
    skeleton = _mixed_skeleton()
    clip = _random_motion(skeleton, 5, seed=2)
    with rigid_start.float64():
        local, root = rigid_start.analytic_start(skeleton, jnp.asarray(kinematics.positions(clip)))
    local, root = np.asarray(local), np.asarray(root)
    h = rigid_bound.FD_STEP
    exact, zero = rigid_bound._output_jacobian(skeleton, local, root, None, h)
    by_differences, error = rigid_bound._output_jacobian(skeleton, local, root, lambda c: c, h)
    assert not zero.any() and exact.shape == by_differences.shape
    # the turns a joint's channels can express: all three, or (one channel) about its axis;
    # the fit's tangents lie there, and the differences see only their expressible part
    kept = [
        3 * j + "XYZ".index(c[0])
        for j, joint in enumerate(skeleton.joints)
        for c in joint.channels
        if c.endswith("rotation")
    ]
    kept += [3 * len(skeleton.joints) + a for a in range(3)]
    rounding = 4 * np.finfo(np.float64).eps * np.abs(kinematics.positions(clip)).max() / h
    difference = np.abs(by_differences - exact)[..., kept]
    assert np.all(difference <= error[..., kept] + rounding)
    assert np.abs(exact[..., kept]).max() > 10.0  # cm per radian: not a comparison of zeros


@pytest.mark.parametrize("which", ["mixed", "synthetic"])
def test_tree_layout_solve_equals_a_dense_solve(which):
    """rigid_tree: the systems of a batch of frames, factored in the tree layout, solve as the
    same matrices assembled densely do (float64: agreement to rounding), on a skeleton with
    partial joints and on the corpus's 64-node one (chains of 13 through the fingers)."""
    skeleton = _mixed_skeleton() if which == "mixed" else synthetic.skeleton()
    motion = _random_motion(skeleton, 5, seed=2)
    positions = _stretch(kinematics.positions(motion), skeleton.parents, seed=3)
    structure = rigid._structure(skeleton)
    layout = rigid_tree.tree(structure.parents, structure.free)
    a = len(structure.free)
    rng = np.random.default_rng(1)
    with rigid_start.float64():
        pos = jnp.asarray(positions)
        blocks = jax.vmap(lambda p, s: rigid._tree_system(structure, p, s, 0.1))(
            pos, jnp.asarray(rng.uniform(0.0, 8.0, (len(pos), a)))
        )
        g = jnp.asarray(rng.normal(size=(len(pos), a + 2, 3))).at[:, -1].set(0.0)
        solve = jax.jit(lambda b, g: rigid_tree.solve(layout, rigid_tree.factor(layout, b), g))
        x = np.asarray(solve(blocks, g))
    dense = np.zeros((len(pos), 3 * (a + 1), 3 * (a + 1)))
    for b in range(a + 1):  # every stored block and its mirror
        for k in np.flatnonzero(layout.valid[b]):
            r = layout.ancestors[b, k]
            dense[:, 3 * r : 3 * r + 3, 3 * b : 3 * b + 3] = blocks[:, b, k]
            dense[:, 3 * b : 3 * b + 3, 3 * r : 3 * r + 3] = np.swapaxes(blocks[:, b, k], -1, -2)
    expected = np.linalg.solve(dense, np.asarray(g)[:, :-1].reshape(len(pos), -1, 1))[..., 0]
    np.testing.assert_allclose(x[:, :-1].reshape(len(pos), -1), expected, rtol=1e-8, atol=1e-10)
    assert not x[:, -1].any()  # the spare row
