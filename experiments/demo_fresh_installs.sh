#!/usr/bin/env bash
# README command 1 (the demo) RUNS times in a row, each in a fresh clone of COMMIT, a new venv and
# an empty cache directory (pip keeps its download cache; numba's and JAX's start empty), one
# JSON line per run appended to OUT: bash experiments/demo_fresh_installs.sh COMMIT OUT [RUNS]
set -u
repo=$(git -C "$(dirname "$0")" rev-parse --show-toplevel)
commit=$1 out=$(realpath "$2") runs=${3:-10}
scratch=$(mktemp -d)
for i in $(seq 1 "$runs"); do
  d=$scratch/run$i
  git clone -q "$repo" "$d" && git -C "$d" checkout -q "$commit"
  cd "$d" || exit 1
  cache=$(mktemp -d)
  start=$(date +%s)
  env -u NUMBA_CACHE_DIR XDG_CACHE_HOME="$cache" \
    bash -c "$(grep -m1 -E '^python3 -m venv \.venv && .*gesture-jax demo' README.md)" > demo.log 2>&1
  rc=$?
  end=$(date +%s)
  ok=true
  for m in proposed baseline; do test -s "demo_run/$m/eval/metrics.json" || ok=false; done
  printf '{"run": %d, "commit": "%s", "exit_code": %d, "metrics_written": %s, "wall_s": %d, "load_at_end": "%s"}\n' \
    "$i" "$commit" "$rc" "$ok" "$((end - start))" "$(cut -d' ' -f1-3 /proc/loadavg)" >> "$out"
  rm -rf "$d/.venv" "$d/demo_run/corpus" "$cache"
done
