"""Load on ``gesture-jax serve``: N concurrent clients streaming speech at real-time pace.

    python -m benchmarks.serve_load --workdir W --out experiments/results/serve-load-cpu.json

The server runs as its own process (``gesture-jax serve`` on 127.0.0.1); the clients share one
asyncio loop in this process, each streaming a different synthetic utterance in 100 ms chunks at
real-time pace. Per N and output (``positions``, ``bvh``) it reports the time from sending an
audio chunk to the arrival of each pose frame that chunk completed (the model's own look-ahead
excluded: it is the chunk that completes a frame), p50/p99/max over all frames of all clients
(and p99 apart for the frames completed by audio chunks and those the ``end`` message flushes:
every stream ends at once here, the worst case for the flush),
whether the server keeps up (every stream's end message back within a second of its last chunk)
and whether N stays real-time (keeps up, and p99 under the output's budget: ``--budget-ms`` for
positions, 100 ms, ``--bvh-budget-ms`` for BVH, 150 ms). N runs through ``--levels`` (default:
doubling from 1) until the server no longer keeps up (bounded by ``--max-n`` and
``--max-seconds``). Without
``--workdir`` the demo-sized model (``smoke`` config on the demo corpus) is trained first into
a temporary folder. The machine's load average is recorded before and after each level: on a
shared machine the figures move with it. A sampled run (``proposed:sampled``) streams a
different sample per client (client i asks for sample seed i); its look-ahead (``latency_s``)
includes the wait for the rest of a chunk, and, as for any run, is not in the latencies.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import load_avg, machine
from gesture_jax import client, demo, sampling, synthetic, train
from gesture_jax import config as config_lib
from gesture_jax.workdir import Workdir

SR = 16000


def _train_demo_model(root: Path) -> Path:
    corpus = synthetic.write_corpus(
        root / "corpus", utterances=demo.DEMO_UTTERANCES, **demo.DEMO_CORPUS
    )
    work = root / "proposed"
    config = config_lib.get_config("proposed", "smoke")
    config.data.root, config.seeds = str(corpus), 1
    train.fit(config, work, progress=False)
    return work


def _start_server(workdir: Path, port: int) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "gesture_jax.cli", "serve", "--workdir", str(workdir)]
    cmd += ["--port", str(port), "--max-connections", "256"]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, bufsize=1
    )
    for line in proc.stdout:  # the line "serving on http://127.0.0.1:PORT/ ..."
        if line.startswith("serving on"):
            return proc
    raise RuntimeError(f"gesture-jax serve exited with {proc.wait()}")


async def _level(
    url: str, n: int, output: str, seconds: float, chunk_ms: float, sampled: bool = False
) -> dict:
    rng = np.random.default_rng(n)
    signals = [synthetic.utterance(rng, seconds, sr=SR)[0][: int(seconds * SR)] for _ in range(n)]
    outputs = ("positions",) if output == "positions" else ("bvh",)
    start = time.perf_counter()
    results = await asyncio.gather(
        *(
            client.stream(
                url,
                s,
                SR,
                outputs=outputs,
                chunk_s=chunk_ms / 1000,
                realtime=True,
                sample_seed=i if sampled else None,
            )
            for i, s in enumerate(signals)
        ),
        return_exceptions=True,
    )
    wall = time.perf_counter() - start
    failed = [r for r in results if isinstance(r, BaseException)]
    if failed:  # e.g. a keepalive timeout: the server fell too far behind
        return {"n": n, "failed_streams": len(failed), "error": str(failed[0]), "end_lag_s": None}
    ms = 1000 * np.concatenate([r.latency_s[output] for r in results])
    by_end = np.concatenate([r.by_end[output] for r in results])  # the flush's frames
    # the end message comes back after the flush: its lag behind the stream's own duration
    end_lag = wall - seconds
    p99 = float(np.percentile(ms, 99))
    return {
        "n": n,
        "lookahead_s": results[0].ready["latency_s"][output],
        "frames": int(len(ms)),
        "p50_ms": round(float(np.median(ms)), 2),
        "p99_ms": round(p99, 2),
        "max_ms": round(float(ms.max()), 2),
        "during_speech_p99_ms": round(float(np.percentile(ms[~by_end], 99)), 2),
        "after_end_frames": int(by_end.sum()),
        "after_end_p99_ms": round(float(np.percentile(ms[by_end], 99)), 2)
        if by_end.any()
        else None,
        "end_lag_s": round(end_lag, 3),
    }


def run(args) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(args.workdir) if args.workdir else _train_demo_model(Path(tmp))
        sampled = sampling.is_sampled(Workdir(workdir).load_config())
        proc = _start_server(workdir, args.port)
        url = f"ws://127.0.0.1:{args.port}"
        started = time.time()
        out = {
            "benchmark": "serve_load",
            "workdir": str(workdir),
            "sampled": sampled,
            "machine": machine(),
            "note": "a shared machine (other engineers' jobs running): see load_avg per level",
            "chunk_ms": args.chunk_ms,
            "seconds_per_stream": args.seconds,
            "budget_ms": {"positions": args.budget_ms, "bvh": args.bvh_budget_ms},
            "results": {},
            "max_realtime_n": {},
            "max_keeps_up_n": {},
        }
        try:
            asyncio.run(_level(url, 1, "positions", 2.0, args.chunk_ms))  # warm the server
            levels = args.levels or [1 << k for k in range(args.max_n.bit_length())]
            for output in args.outputs:
                rows = []
                budget = args.bvh_budget_ms if output == "bvh" else args.budget_ms
                for n in levels:
                    if n > args.max_n or time.time() - started > args.max_seconds:
                        break
                    before = load_avg()
                    row = asyncio.run(_level(url, n, output, args.seconds, args.chunk_ms, sampled))
                    row["load_avg_before"], row["load_avg_after"] = before, load_avg()
                    row["keeps_up"] = row["end_lag_s"] is not None and row["end_lag_s"] < 1.0
                    row["realtime"] = row["keeps_up"] and row["p99_ms"] < budget
                    rows.append(row)
                    print(json.dumps({"output": output, **row}), flush=True)
                    if not row["keeps_up"]:
                        break
                out["results"][output] = rows
                for key in ("realtime", "keeps_up"):
                    ok = [r["n"] for r in rows if r[key]]
                    out[f"max_{key}_n"][output] = max(ok) if ok else 0
        finally:
            proc.terminate()  # SIGTERM: closes the connections with 1001, then exits
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        out["seconds"] = round(time.time() - started, 1)
        return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workdir", default=None, help="a trained run (default: train the demo one)")
    p.add_argument("--out", default=None, help="also write the JSON here")
    p.add_argument("--port", type=int, default=8799)
    p.add_argument("--outputs", nargs="+", default=["positions", "bvh"])
    p.add_argument("--seconds", type=float, default=8.0, help="speech per stream")
    p.add_argument("--chunk-ms", type=float, default=100.0)
    p.add_argument("--budget-ms", type=float, default=100.0, help="positions p99 budget")
    p.add_argument("--bvh-budget-ms", type=float, default=150.0, help="BVH p99 budget")
    p.add_argument("--levels", type=int, nargs="+", default=None, help="stream counts to try")
    p.add_argument("--max-n", type=int, default=64)
    p.add_argument("--max-seconds", type=float, default=900.0)
    args = p.parse_args(argv)
    result = run(args)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        from gesture_jax.fileio import write_text

        write_text(args.out, text + "\n")


if __name__ == "__main__":
    main()
