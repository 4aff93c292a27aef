"""Dependencies that will not rot (issue 20): only JAX's public API, importing changes no global
JAX state, the fused threefry draws JAX's own bits, and batch environments are detected from
their documented variables. With :mod:`test_floor_subset` it is CI's quick subset, whose
DeprecationWarnings are errors (``pytestmark``; imports in a ``-W error`` subprocess)."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax import distributed, threefry

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.filterwarnings("error::DeprecationWarning")


def test_no_private_jax_modules_are_used():
    private = re.compile(r"jax\._src|from jax import _src")
    hits = [
        f"{path.relative_to(REPO)}:{n}"
        for folder in ("gesture_jax", "benchmarks", "experiments")
        for path in sorted((REPO / folder).rglob("*.py"))
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if private.search(line)
    ]
    assert hits == []


_PURITY = """
import importlib, json, pkgutil
import jax

def snapshot():
    key = jax.random.key(7)
    program = jax.jit(lambda k, x: jax.random.bernoulli(k, 0.9, (5, 61, 8)) * x.sum())
    config = {n: repr(getattr(jax.config, n)) for n in dir(jax.config) if n.startswith("jax_")}
    return {"lowering": program.lower(key, jax.numpy.ones(3)).as_text(), "config": config}

before = snapshot()
import gesture_jax
names = [m.name for m in pkgutil.walk_packages(gesture_jax.__path__, "gesture_jax.")]
for name in names:
    importlib.import_module(name)
after = snapshot()
print(json.dumps({"modules": names, "same_lowering": before["lowering"] == after["lowering"],
                  "changed_config": sorted(k for k in before["config"]
                                           if before["config"][k] != after["config"].get(k))}))
"""


def test_importing_gesture_jax_changes_no_global_jax_state(request):
    """Every module imported: a small jitted random program lowers to the same text and no
    ``jax_*`` config value changes. Importing raises no DeprecationWarning, as this module's
    tests do not, unless pytest's warnings plugin is off (``-p no:warnings``: CI's floor
    versions, whose old libraries call their newer dependencies' deprecated names)."""
    strict = request.config.pluginmanager.has_plugin("warnings")
    proc = subprocess.run(
        [sys.executable, *(["-W", "error::DeprecationWarning"] if strict else []), "-c", _PURITY],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.splitlines()[-1])
    assert {"gesture_jax.models", "gesture_jax.train", "gesture_jax.threefry"} <= set(
        report["modules"]
    )
    assert report["same_lowering"] and report["changed_config"] == []


@pytest.mark.parametrize("shape", [(), (1,), (7,), (3, 5), (2, 5, 9)])
def test_fused_threefry_draws_jax_threefry_bits(shape):
    raw = jax.random.PRNGKey(3)
    jax_key, fused = jax.random.wrap_key_data(raw, impl="threefry2x32"), threefry.fast(raw)
    for dtype in (jnp.uint8, jnp.uint16, jnp.uint32):
        np.testing.assert_array_equal(
            jax.random.bits(fused, shape, dtype), jax.random.bits(jax_key, shape, dtype)
        )
    for draw in (
        lambda k: jax.random.normal(k, shape),
        lambda k: jax.random.bernoulli(k, 0.9, shape),
        lambda k: jax.random.uniform(jax.random.split(k, (2, 3))[1, 2], shape),
        lambda k: jax.random.normal(jax.random.fold_in(k, 11), shape),
    ):
        np.testing.assert_array_equal(jax.jit(draw)(fused), jax.jit(draw)(jax_key))


def test_rigid_start_computes_in_float64_on_this_jax():
    """rigid_start's float64 context (the fit's exact-arithmetic stand-in) exists on every JAX
    pyproject.toml allows (its name moved between versions), and is left behind on exit."""
    from gesture_jax import rigid_start

    with rigid_start.float64():
        assert jnp.ones(2).dtype == jnp.float64
        assert (jnp.float32(1) + jnp.ones(2)).dtype == jnp.float64
    assert jnp.ones(2).dtype == jnp.float32


def test_fused_threefry_keys_are_jax_threefry_keys():
    raw = jax.random.PRNGKey(5)
    data = jax.random.key_data
    np.testing.assert_array_equal(data(jax.random.key(5, impl=threefry.IMPL)), raw)
    np.testing.assert_array_equal(
        data(jax.random.fold_in(threefry.fast(raw), 9)), jax.random.fold_in(raw, 9)
    )
    np.testing.assert_array_equal(
        data(jax.random.split(threefry.fast(raw), 4)), jax.random.split(raw, 4)
    )
    keys = jax.random.split(raw, 3)  # under vmap, as the stacked seeds draw their dropout masks
    fused = jax.jit(jax.vmap(lambda k: jax.random.bernoulli(threefry.fast(k), 0.5, (4, 61))))
    stock = jax.jit(jax.vmap(lambda k: jax.random.bernoulli(k, 0.5, (4, 61))))
    np.testing.assert_array_equal(fused(keys), stock(keys))
    assert not np.array_equal(fused(keys)[0], fused(keys)[1])


# ----------------------------------------------------------------------------- batch environments

_SLURM = {
    "SLURM_JOB_ID": "4242",
    "SLURM_STEP_NODELIST": "localhost",
    "SLURM_NTASKS": "2",
    "SLURM_PROCID": "0",
    "SLURM_LOCALID": "0",
}


@pytest.mark.parametrize(
    "environ, expected",
    [
        ({}, None),
        (_SLURM, ("slurm", 2)),
        ({k: v for k, v in _SLURM.items() if k != "SLURM_STEP_NODELIST"}, None),  # salloc shell
        ({"OMPI_MCA_orte_hnp_uri": "1.2.3.4:5", "OMPI_COMM_WORLD_SIZE": "4"}, ("ompi", 4)),
        ({"OMPI_COMM_WORLD_SIZE": "4"}, None),  # not started by mpirun
    ],
)
def test_batch_environments_are_read_from_their_variables(environ, expected):
    assert distributed.detected_cluster(environ) == expected


_JOIN = """
from gesture_jax import distributed
print("JOINED", distributed.initialize(timeout_s=60), flush=True)
import jax
print("INDEX", jax.process_index(), flush=True)
"""


def _slurm_job_id_with_free_port() -> int:
    """A SLURM job id whose coordinator port (JAX: 61440 + id mod 4096) is free here."""
    for job in range(1000, 1000 + 4096):
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", 61440 + job % 4096))
            except OSError:
                continue
            return job
    pytest.skip("no free port in 61440..65535")


@pytest.mark.xdist_group("processes")  # conftest: one multi-process test at a time
def test_two_processes_of_a_slurm_step_join_through_jax_detection():
    """Two processes with a SLURM step's variables (on localhost) join one run with no flags."""
    job = str(_slurm_job_id_with_free_port())
    procs = []
    for i in range(2):
        env = {**os.environ, **_SLURM, "SLURM_JOB_ID": job, "SLURM_PROCID": str(i)}
        env.update(SLURM_LOCALID=str(i), JAX_PLATFORMS="cpu")
        procs.append(
            subprocess.Popen(
                [sys.executable, "-c", _JOIN],
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                env=env,
                cwd=REPO,
            )
        )
    outputs = [p.communicate(timeout=180)[0] for p in procs]
    for i, (p, out) in enumerate(zip(procs, outputs)):
        assert p.returncode == 0, out[-3000:]
        assert "JOINED 2" in out and f"INDEX {i}" in out, out[-3000:]
