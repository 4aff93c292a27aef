"""``gesture-jax serve``: streamed output equals offline generation; faults and security.

One server (in a thread with its own event loop) serves the tiny trained run; clients run in the
test's own loop. Each fault gets its close code and one log line while a well-behaved client,
connected at the same time, still gets output equal to offline generation.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import urllib.error
import urllib.request

import numpy as np
import pytest
import soundfile
from helpers import assert_within, running
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from gesture_jax import (
    audio,
    bvh,
    cli,
    client,
    generate,
    kinematics,
    retarget,
    rigid,
    rigid_bound,
    serve,
    streaming,
    synthetic,
    viewer,
)
from gesture_jax import data as data_lib

SR = 16000
TOKEN = "s3cret-token-0123456789"
# Streamed positions differ from offline ones by float32 rounding of differently batched network
# calls: within streaming.offline_difference_bound, derived for any CPU. BVH output is compared in
# forward kinematics (cm), within rigid_bound.difference_bound: the fit's gain times the largest
# of those position bounds, plus the fit's own float32 rounding.


@pytest.fixture(scope="module")
def speech() -> np.ndarray:
    signal, _ = synthetic.utterance(np.random.default_rng(7), 3.0, sr=SR)
    return signal.astype(np.float32)


@pytest.fixture(scope="module")
def server(trained_proposed):
    s = serve.GestureServer(
        trained_proposed[0],
        limits=serve.Limits(max_connections=4, max_message_bytes=1 << 16, max_pending=128),
    )
    s.warmup()
    return s


@pytest.fixture(scope="module")
def url(server):
    with running(server) as u:
        yield u


@pytest.fixture(scope="module")
def offline(trained_proposed, speech):
    """Offline positions, their rigid fit, and the bound on streamed positions' difference."""
    run = trained_proposed[1]
    gen = generate.Generator(run, 0)
    raw = gen(speech, SR)
    bound = streaming.offline_difference_bound(gen, speech, SR)
    return raw, rigid.fit(run.skeleton, raw, 0.05), bound


@pytest.fixture(scope="module")
def own_skeleton(trained_proposed) -> bvh.Clip:
    """The run's skeleton as a file: the ``--skeleton`` target of the retargeting tests."""
    return bvh.read(trained_proposed[0] / "skeleton.bvh")


@pytest.fixture(scope="module")
def fit_rows(trained_proposed, offline, own_skeleton) -> dict[str, np.ndarray]:
    """The fit's exact gain per output coordinate (rigid_bound.row_sums, (T, M, 3)) at the offline
    positions, for the fitted clip and through retargeting onto ``own_skeleton``: one pass of
    tangents for both (one and a half to two CPU minutes). Every BVH checked here fits positions
    within the stream bound of these, or of the same speech read back from 16 bits: the gain
    there differs at second order, which difference_bound leaves out."""
    onto = lambda clip: retarget.retarget(clip, own_skeleton)
    rows = rigid_bound.row_sums(trained_proposed[1].skeleton, offline[0], (None, onto))
    return dict(zip(("fit", "retargeted"), rows))


def fk_bound(skeleton, raw, rows: np.ndarray) -> np.ndarray:
    """rigid_bound.difference_bound per output coordinate (T, M, 3) for two fits of the same
    positions ``raw`` (d = 0: only the two fits' own rounding differs), at the fit's gain per
    coordinate ``rows``."""
    scale = float(np.abs(raw - raw[0, 0]).max())
    return rigid_bound.difference_bound(skeleton, rows, 0.0, scale)


@pytest.fixture(scope="module")
def fk_atol(trained_proposed, offline, fit_rows) -> np.ndarray:
    """The BVH stream fits the very positions it sends: against the offline fit of those, only
    the two fits' own rounding differs."""
    return fk_bound(trained_proposed[1].skeleton, offline[0], fit_rows["fit"])


def assert_fk_within(fk: np.ndarray, expected: np.ndarray, atol: np.ndarray) -> None:
    """Node positions within ``atol`` cm of ``expected``, coordinate by coordinate."""
    excess = np.abs(fk - expected) / atol
    assert excess.max() <= 1.0, (
        f"{excess.max():.3g} × the bound at {np.unravel_index(excess.argmax(), excess.shape)}"
    )


def assert_same_motion(values, clip, atol: np.ndarray) -> None:
    """Channel values give the clip's forward kinematics within ``atol`` cm (per coordinate)."""
    assert values.shape == clip.values.shape
    fk = kinematics.positions(clip.with_values(np.asarray(values, np.float64)))
    assert_fk_within(fk, kinematics.positions(clip), atol)


def assert_equal_offline(received: client.Received, offline, fk_atol) -> None:
    raw, clip, bound = offline
    assert_within(received.positions, raw, bound)
    if received.values is not None:  # the fit of the positions sent, streamed and offline
        same_input = rigid.fit(clip, received.positions, clip.frame_time)
        assert_same_motion(received.values, same_input, fk_atol)


def test_positions_and_bvh_equal_offline(url, speech, offline, trained_proposed, fk_atol):
    got = asyncio.run(client.stream(url, speech, SR, outputs=("positions", "bvh"), chunk_s=0.137))
    assert_equal_offline(got, offline, fk_atol)
    ready = got.ready
    assert ready["fps"] == 20 and ready["outputs"] == ["positions", "bvh"]
    assert ready["bvh"]["names"] == trained_proposed[1].skeleton.joint_names
    names = ready["positions"]["names"]
    assert ready["positions"]["left"] == viewer.left_side(names)
    assert ready["positions"]["left"][names.index("LeftHand")]
    assert not ready["positions"]["left"][names.index("RightHand")]
    hands = [names.index(h) for h in ("LeftHand", "RightHand")]
    assert fk_atol[:, hands].max() < 0.1  # cm: tight enough to matter (hands move ~1 cm a frame)
    assert got.end == {"type": "end", "utterance": 0, "frames": len(offline[0])}
    stream_latency = ready["latency_s"]["positions"]
    assert stream_latency == pytest.approx(15 / 20 + 0.01)
    assert ready["latency_s"]["bvh"] > stream_latency


def test_client_files_equal_generate_files(url, speech, trained_proposed, fit_rows, tmp_path):
    wav = tmp_path / "speech.wav"
    soundfile.write(wav, speech, SR, subtype="PCM_16")
    expected = generate.generate_files(trained_proposed[0], wav, tmp_path / "offline", video=False)
    rc = cli.main(["client", "--url", url, "--audio", str(wav), "--out", str(tmp_path / "live")])
    assert rc == 0
    rc = cli.main(
        ["client", "--url", url, "--audio", str(wav), "--bvh", "--out", str(tmp_path / "live")]
    )
    assert rc == 0
    by_suffix = {p.name.split(".", 1)[1]: p for p in expected}
    live = lambda suffix: tmp_path / f"live.{suffix}"
    raw, live_raw = np.load(by_suffix["raw.npy"]), np.load(live("raw.npy"))  # the --bvh run's
    pcm = audio.read_audio(wav)[0]  # both sides read the 16-bit file, not ``speech``
    bound = streaming.offline_difference_bound(generate.Generator(trained_proposed[1], 0), pcm, SR)
    assert_within(live_raw, raw, bound)
    skeleton = trained_proposed[1].skeleton
    a, b = bvh.read(live("bvh")), bvh.read(by_suffix["bvh"])
    assert a.joint_names == b.joint_names and a.frame_time == pytest.approx(b.frame_time)
    same_input = rigid.fit(skeleton, live_raw, b.frame_time)  # what the stream fitted
    fk_atol = fk_bound(skeleton, live_raw, fit_rows["fit"])
    assert_same_motion(a.values, same_input, fk_atol)
    fk = kinematics.positions(same_input)
    assert_fk_within(np.load(live("npy")), fk, fk_atol)


def test_two_utterances_on_one_connection(url, speech, trained_proposed):
    gen = generate.Generator(trained_proposed[1], 0)
    first, second = speech[: 2 * SR], speech[2 * SR :]

    async def go():
        async with connect(url) as ws:
            await ws.send(json.dumps({"type": "hello", "sample_rate": SR, "format": "float32"}))
            ready = json.loads(await ws.recv())
            out = []
            for part in (first, second):
                for a in range(0, len(part), 3000):
                    await ws.send(part[a : a + 3000].tobytes())
                await ws.send(json.dumps({"type": "end"}))
                frames = []
                while isinstance(m := await ws.recv(), bytes):
                    kind, utt, index, _ = serve.HEADER.unpack_from(m)
                    assert (kind, utt, index) == (1, len(out), len(frames))
                    frames.append(np.frombuffer(m, "<f4", offset=serve.HEADER.size))
                assert json.loads(m)["utterance"] == len(out)
                out.append(np.stack(frames).reshape(len(frames), -1, 3))
            return ready, out

    ready, (a, b) = asyncio.run(go())
    assert ready["format"] == "float32"
    assert_within(a, gen(first, SR), streaming.offline_difference_bound(gen, first, SR))
    assert_within(b, gen(second, SR), streaming.offline_difference_bound(gen, second, SR))


async def _close_of(ws) -> tuple[int, str]:
    """Read until the server closes (at most a minute); its close code and reason."""

    async def drain():
        with contextlib.suppress(ConnectionClosed):
            while True:
                await ws.recv()

    await asyncio.wait_for(drain(), 60)
    return ws.close_code, ws.close_reason


async def _fault(url, *messages, **connect_args) -> tuple[int, str]:
    async with connect(url, **connect_args) as ws:
        for m in messages:
            await ws.send(m)
        return await _close_of(ws)


HELLO = json.dumps({"type": "hello", "sample_rate": SR, "format": "float32"})


async def _slow_reader(url, server) -> tuple[int, str]:
    """A client that reads nothing (a tiny receive buffer) while sending audio as fast as it can,
    until the server has given up on it; then its close code as it reads what was buffered
    (1006 rather than 1008 where the server's close frame could not be written in time)."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", int(url.rsplit(":", 1)[1])))
    others = set(server.active)
    async with connect(url, sock=sock, max_queue=1) as ws:
        await ws.send(HELLO)
        for _ in range(200):  # this connection's id on the server, once its handler runs
            if mine := set(server.active) - others:
                break
            await asyncio.sleep(0.05)
        assert len(mine) == 1
        noise = np.random.default_rng(0).uniform(-0.3, 0.3, 8000).astype(np.float32)
        with contextlib.suppress(ConnectionClosed):
            for _ in range(200):  # 100 s of audio: 2000 frames, far more than the buffers hold
                await ws.send(noise.tobytes())
        for _ in range(1200):  # until the server has dropped the connection (at most a minute)
            if not mine & set(server.active):
                break
            await asyncio.sleep(0.05)
        return await _close_of(ws)


async def _disconnect_mid_utterance(url, server, speech) -> int:
    ws = await connect(url)
    await ws.send(HELLO)
    await ws.recv()
    await ws.send(speech[:SR].tobytes())
    ws.transport.abort()  # gone without a close frame, mid-utterance
    for _ in range(200):
        if len(server.active) <= 1:  # only the well-behaved client is left
            break
        await asyncio.sleep(0.05)
    return len(server.active)


async def _too_many(url, server) -> tuple[tuple[int, str], int]:
    """Fill the server up, then one more: its close, and how many were held open."""
    holders = []
    while len(server.active) < server.limits.max_connections:
        holders.append(await connect(url))
        await asyncio.sleep(0.05)
    try:
        return await _fault(url), len(holders)
    finally:
        for h in holders:
            await h.close()


def test_faults_close_with_a_code_and_one_log_line(url, server, speech, offline, fk_atol, caplog):
    caplog.set_level(logging.INFO, logger="gesture_jax.serve")

    async def go():
        good = asyncio.create_task(
            client.stream(url, speech, SR, outputs=("positions", "bvh"), realtime=True)
        )
        await asyncio.sleep(0.3)
        too_many, held = await _too_many(url, server)  # while the good client is connected
        left = await _disconnect_mid_utterance(url, server, speech)
        codes = {
            "binary first": await _fault(url, b"\x00\x01"),
            "malformed hello": await _fault(url, "{not json"),
            "unsupported rate": await _fault(url, json.dumps({"type": "hello", "sample_rate": 7})),
            "huge rate": await _fault(url, json.dumps({"type": "hello", "sample_rate": 10**9})),
            "unsupported format": await _fault(
                url, json.dumps({"type": "hello", "sample_rate": SR, "format": "mulaw"})
            ),
            "sample seed": await _fault(  # a deterministic run
                url, json.dumps({"type": "hello", "sample_rate": SR, "sample_seed": 0})
            ),
            "malformed later": await _fault(url, HELLO, "[1, 2"),
            "oversize": await _fault(url, HELLO, bytes(1 << 17)),
            "odd bytes": await _fault(url, HELLO, b"\x00" * 6),
            "clipping": await _fault(url, HELLO, np.full(160, 2.0, np.float32).tobytes()),
            "slow reader": await _slow_reader(url, server),
            "too many": too_many,
        }
        return codes, held, left, await good

    codes, held, left, good = asyncio.run(go())
    assert {k: c for k, (c, _) in codes.items()} == {
        "binary first": 1008,
        "malformed hello": 1007,
        "unsupported rate": 1003,
        "unsupported format": 1003,
        "huge rate": 1003,
        "sample seed": 1003,
        "malformed later": 1007,
        "oversize": 1009,
        "odd bytes": 1007,
        "clipping": 1007,
        "slow reader": codes["slow reader"][0],
        "too many": 1013,
    }
    assert codes["slow reader"][0] in (1006, 1008) and "try again" in codes["too many"][1]
    assert codes["sample seed"][1] == "sample_seed: this run is deterministic (not a sampled model)"
    assert left == 1  # the aborted connection's session is gone
    assert_equal_offline(good, offline, fk_atol)  # the well-behaved client, connected all along
    lines = [r.getMessage() for r in caplog.records if r.name == "gesture_jax.serve"]
    closed = [m for m in lines if " closed: " in m]
    # one line per connection: the faults, the holders, the aborted one and the good client
    assert len(closed) == len(codes) + held + 2
    for code in (1003, 1007, 1008, 1009, 1013, 1006):
        assert any(f" closed: {code} " in m for m in closed), code
    # the server gave up on the slow reader: its queue stayed bounded
    assert sum(" closed: 1008 slow reader: 128 frame messages unread" in m for m in closed) == 1
    assert server.active == {}


def test_each_connection_streams_its_own_sample(sampled_run, speech, tmp_path):
    """A sampled run: two connections at once, one asking for sample seed 5, one for none (0);
    each gets its seed back in ``ready`` and offline sampling with it, bit for bit; so does
    ``gesture-jax client --sample-seed``."""
    workdir, run = sampled_run
    wav = tmp_path / "speech.wav"
    soundfile.write(wav, speech, SR, subtype="FLOAT")
    server = serve.GestureServer(workdir, limits=serve.Limits(max_connections=4))
    hello = {"type": "hello", "sample_rate": SR}

    async def go(url):
        streams = asyncio.gather(
            client.stream(url, speech, SR, chunk_s=0.137, sample_seed=5),
            client.stream(url, speech, SR, chunk_s=0.05),
        )
        bad = [
            await _fault(url, json.dumps(hello | {"sample_seed": seed}))
            for seed in (-1, 2**32, True, "5")
        ]
        return await streams, bad

    with running(server) as url:
        (five, default), bad = asyncio.run(go(url))
        argv = ["client", "--url", url, "--audio", str(wav), "--out", str(tmp_path / "live")]
        assert cli.main([*argv, "--sample-seed", "7"]) == 0
    pcm = audio.read_audio(wav)[0]
    np.testing.assert_array_equal(
        np.load(tmp_path / "live.raw.npy"), generate.Generator(run, 0, sample_seed=7)(pcm, SR)
    )
    assert (five.ready["sample_seed"], default.ready["sample_seed"]) == (5, 0)
    np.testing.assert_array_equal(
        five.positions, generate.Generator(run, 0, sample_seed=5)(speech, SR)
    )
    np.testing.assert_array_equal(default.positions, generate.Generator(run, 0)(speech, SR))
    future, chunk = data_lib.future_frames(run.config.data), run.config.sampling.chunk
    assert five.ready["latency_s"]["positions"] == pytest.approx((future + chunk - 1) / 20 + 0.01)
    assert [code for code, _ in bad] == [1003] * 4
    assert all("sample_seed must be 0 to 4294967295" in reason for _, reason in bad)


def test_security(trained_proposed, tmp_path, capsys, caplog, speech):
    assert cli.main(["serve", "--workdir", str(tmp_path), "--host", "0.0.0.0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --host: 0.0.0.0 is reachable")
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    assert serve.read_token(token_file) == TOKEN
    server = serve.GestureServer(trained_proposed[0], token=TOKEN)
    caplog.set_level(logging.INFO, logger="gesture_jax.serve")

    async def go(url):
        port = int(url.rsplit(":", 1)[1])
        refused = {}
        for name, args in {
            "no token": {},
            "wrong token": {"additional_headers": {"Authorization": "Bearer nope"}},
            "cross-site page": {
                "additional_headers": {"Authorization": f"Bearer {TOKEN}"},
                "origin": "http://evil.example",
            },
        }.items():
            with pytest.raises(InvalidStatus) as exc:
                await connect(url, **args)
            refused[name] = exc.value.response.status_code
        sock = socket.create_connection(("127.0.0.1", port))  # DNS rebinding: a foreign Host
        with pytest.raises(InvalidStatus) as exc:
            await connect(f"ws://rebound.example:{port}/?token={TOKEN}", sock=sock)
        refused["foreign host"] = exc.value.response.status_code
        assert server.active == {}  # refused in the handshake: no session, no audio read
        same_site = f"http://127.0.0.1:{port}"
        async with connect(f"{url}/?token={TOKEN}", origin=same_site) as ws:  # the live page
            await ws.send(HELLO)
            assert json.loads(await ws.recv())["type"] == "ready"
        got = await client.stream(url, speech[:SR], SR, token=TOKEN)
        return refused, got

    with running(server) as url:
        assert server.host == "127.0.0.1"
        refused, got = asyncio.run(go(url))
    assert refused == {
        "no token": 401,
        "wrong token": 401,
        "cross-site page": 403,
        "foreign host": 403,
    }
    assert len(got.positions) == 20
    assert not [
        r for r in caplog.records if " closed: " in r.getMessage() and "1000" not in r.getMessage()
    ]


def test_default_bind_is_loopback():
    args = cli.build_parser().parse_args(["serve", "--workdir", "W"])
    assert args.host == "127.0.0.1" and serve.is_loopback(args.host)
    assert not serve.is_loopback("0.0.0.0") and serve.is_loopback("::1")
    serve.check_host("localhost", None)
    with pytest.raises(serve.ConfigError, match="--token-file"):
        serve.check_host("192.168.1.5", None)


def test_retargeted_bvh_in_small_groups(trained_proposed, speech, offline, own_skeleton, fit_rows):
    """``--skeleton``: the BVH output on another skeleton, as ``generate --skeleton`` writes it;
    ``bvh_group`` 1 gives each BVH frame as soon as the fit's own look-ahead allows."""
    workdir, run = trained_proposed
    onto = lambda clip: retarget.retarget(clip, own_skeleton)
    with running(serve.GestureServer(workdir, target=own_skeleton)) as url:
        got = asyncio.run(
            client.stream(
                url,
                speech,
                SR,
                outputs=("positions", "bvh"),
                skeleton="target",
                bvh_group=1,
                chunk_s=0.2,
            )
        )
        with pytest.raises(client.ServerRefused, match="1003 bvh_group"):
            asyncio.run(client.stream(url, speech[:SR], SR, outputs=("bvh",), bvh_group=50))
    assert got.ready["bvh"]["names"] == own_skeleton.joint_names
    assert got.ready["latency_s"]["bvh"] == pytest.approx(15 / 20 + 0.01 + rigid.ITERATIONS / 20)
    assert_within(got.positions, offline[0], offline[2])
    expected = onto(rigid.fit(run.skeleton, got.positions, 0.05))  # the positions it fitted
    fk_atol = fk_bound(run.skeleton, got.positions, fit_rows["retargeted"])
    assert_same_motion(got.values, expected, fk_atol)


def test_operator_process_logs_health_and_sigterm(trained_proposed, speech, tmp_path):
    """``gesture-jax serve`` as a process: ``/healthz`` without the token (nothing about the run),
    the refusal and close lines on its stderr whatever the root logger's configuration, and
    SIGTERM closes every connection with 1001, then exits 0."""
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN)
    cmd = [sys.executable, "-m", "gesture_jax.cli", "serve", "--workdir", str(trained_proposed[0])]
    cmd += ["--port", "0", "--token-file", str(token_file), "--max-connections", "2"]
    # what a dependency does at import: the root logger at WARNING before serve configures logging
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    boot = "import logging, runpy, sys; logging.basicConfig(level=logging.WARNING); "
    boot += "sys.argv = ['gesture-jax'] + sys.argv[1:]; runpy.run_module('gesture_jax.cli', "
    boot += "run_name='__main__')"
    proc = subprocess.Popen(
        [sys.executable, "-c", boot, *cmd[3:]],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("serving on http://127.0.0.1:"), line + proc.stderr.read()
        port = int(line.split("127.0.0.1:")[1].split("/")[0])
        url = f"ws://127.0.0.1:{port}"
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=30) as r:
            assert (r.status, r.read()) == (200, b"ok\n")
        with pytest.raises(urllib.error.HTTPError) as exc:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz/x", timeout=30)
        assert exc.value.code == 404

        async def go():
            with pytest.raises(InvalidStatus):
                await connect(url)  # no token: refused in the handshake
            got = await client.stream(url, speech[:SR], SR, token=TOKEN)
            ws = await connect(url, additional_headers={"Authorization": f"Bearer {TOKEN}"})
            await ws.send(HELLO)
            assert json.loads(await ws.recv())["type"] == "ready"
            proc.send_signal(signal.SIGTERM)
            return got, await _close_of(ws)

        got, (code, _) = asyncio.run(go())
        assert len(got.positions) == 20 and code == 1001
        assert proc.wait(60) == 0
        err = proc.stderr.read().splitlines()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert sum("refused a handshake without the token" in m for m in err) == 1, err
    closed = [m.split(" closed: ")[1].split()[0] for m in err if " closed: " in m]
    assert closed == ["1000", "1001"], err
