"""One server tick of live BVH fits: the wavefront (staircase) of ``rigid_stream`` against the
windowed re-solve it replaced, for ``--streams`` streams each pushing ``--new`` frames.

    python -m benchmarks.rigid_stream --out experiments/results/rigid-stream-tick-cpu.json

Both sides fit the synthetic corpus's 64-node skeleton to its motion plus 0.3 cm noise (what a
network's output looks like to a fixed skeleton), one stream per utterance. The staircase: every
stream's push is prepared, then ``solve_windows`` (one analytic start of the new frames, one
compiled call of all levels), then finished (its final frames' channel values). The windowed
re-solve (the previous ``rigid_stream``, kept here only): per stream a window of the new frames
and 2 · ITERATIONS frames before them, all windows solved together from the analytic start
(``solve_rotations`` of every window frame, then ``rigid._solve`` with zero weights between the
windows, padded to a power of two). Ticks alternate between the two sides; medians. The
machine's load average is recorded: on a shared machine the figures move with it.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import load_avg, machine, median
from gesture_jax import kinematics, rigid, rigid_stream, synthetic


def _clips(streams: int, seconds: float) -> tuple:
    rng = np.random.default_rng(0)
    clips = [synthetic.utterance(rng, seconds, fps=20)[1] for _ in range(streams)]
    skeleton = clips[0].with_values(clips[0].values[:1])
    noisy = [kinematics.positions(c) + rng.normal(0.0, 0.3, (c.num_frames, 64, 3)) for c in clips]
    return skeleton, noisy


def _windowed_tick(skeleton, structure, windows: list[np.ndarray]) -> dict:
    """The replaced path: every window solved from the analytic start; seconds per part."""
    t0 = time.perf_counter()
    lengths = [len(w) for w in windows]
    bounds = np.cumsum([0, *lengths])
    positions = np.concatenate(windows)
    init = kinematics.solve_rotations(skeleton, positions).values
    t1 = time.perf_counter()
    values, local, root = rigid._start_state(skeleton, init)
    origin = np.repeat(root[bounds[:-1]], lengths, axis=0)
    t = len(positions)
    padded = rigid_stream.bucket(t, 16)
    pad = lambda x: np.concatenate([x, np.repeat(x[-1:], padded - t, axis=0)]).astype(np.float32)
    weights = np.zeros((padded, 2), np.float32)
    weights[1:t, 0] = weights[: t - 1, 1] = 1.0
    weights[bounds[1:-1], 0] = weights[bounds[1:-1] - 1, 1] = 0.0
    new_local, new_root = rigid._solve(
        structure,
        jnp.asarray(skeleton.offsets, jnp.float32),
        jnp.asarray(pad(local)),
        jnp.asarray(pad(root - origin)),
        jnp.asarray(pad(positions - origin[:, None])),
        jnp.asarray(weights),
        jnp.full((len(structure.free),), rigid.SMOOTHNESS, jnp.float32),
        iterations=rigid.ITERATIONS,
    )
    new_local, new_root = jax.block_until_ready((new_local, new_root))
    t2 = time.perf_counter()
    root_out = np.asarray(new_root, np.float64)[:t] + origin
    rigid._write_fit(skeleton, structure, values, np.asarray(new_local, np.float64)[:t], root_out)
    return {"start": t1 - t0, "solve": t2 - t0, "total": time.perf_counter() - t0}


def _staircase_tick(fits, pushes: list[np.ndarray]) -> dict:
    t0 = time.perf_counter()
    windows = [f.prepare(p) for f, p in zip(fits, pushes)]
    solved = rigid_stream.solve_windows(windows)
    t1 = time.perf_counter()
    out = [f.finish(w, s) for f, w, s in zip(fits, windows, solved)]
    assert all(len(v) == len(p) for v, p in zip(out, pushes))
    return {"solve": t1 - t0, "total": time.perf_counter() - t0}


def run(args) -> dict:
    skeleton, clips = _clips(args.streams, args.seconds)
    structure = rigid._structure(skeleton)
    it, new = rigid.ITERATIONS, args.new
    fits = [rigid_stream.StreamingFit(skeleton) for _ in clips]
    warm = 2 * it + new  # frames pushed before timing: every stream's staircase full
    for f, c in zip(fits, clips):
        f.push(c[:warm])
    times: dict[str, list] = {"windowed": [], "staircase": []}
    first = {}
    for tick in range(args.ticks + 1):
        a = warm + tick * new
        pushes = [c[a : a + new] for c in clips]
        windows = [c[a - 2 * it : a + new] for c in clips]
        for side in ("windowed", "staircase") if tick % 2 else ("staircase", "windowed"):
            if side == "windowed":
                row = _windowed_tick(skeleton, structure, windows)
            else:
                row = _staircase_tick(fits, pushes)
            if tick == 0:
                first[side] = row["total"]  # includes compiling
            else:
                times[side].append(row)
    summary = {
        side: {k: round(1000 * median([r[k] for r in rows]), 2) for k in rows[0]}
        for side, rows in times.items()
    }
    return {
        "benchmark": "rigid_stream",
        "machine": machine(),
        "streams": args.streams,
        "new_frames_per_stream": new,
        "iterations": it,
        "nodes": len(skeleton.joints),
        "fitted_joints": len(structure.free),
        "window_frames": 2 * it + new,
        "ticks": args.ticks,
        "median_ms": summary,
        "first_tick_ms": {k: round(1000 * v, 1) for k, v in first.items()},
        "speedup_total": round(summary["windowed"]["total"] / summary["staircase"]["total"], 2),
        "load_avg_end": load_avg(),
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--streams", type=int, default=16)
    p.add_argument("--new", type=int, default=2, help="frames per stream per tick (100 ms)")
    p.add_argument("--ticks", type=int, default=10, help="timed ticks per side")
    p.add_argument("--seconds", type=float, default=6.0, help="speech per stream")
    p.add_argument("--out", default=None, help="also write the JSON here")
    args = p.parse_args(argv)
    text = json.dumps(run(args), indent=2)
    print(text)
    if args.out:
        from gesture_jax.fileio import write_text

        write_text(args.out, text + "\n")


if __name__ == "__main__":
    main()
