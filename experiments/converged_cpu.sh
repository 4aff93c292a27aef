#!/usr/bin/env bash
# Issue 18's results at the converged_cpu setting, most valuable first: the proposed vs baseline
# comparison (MFCC, 3 seeds), Table 1 (the other feature rows at 2 seeds, the issue's minimum: on
# CPU the seeds run one after another, so a seed costs a third of a 3-seed row's ~2 quiet hours),
# Fig. 4 (hand acceleration), the linear probe of each feature set beside the trained networks
# (experiments/feature_probe.py: nothing retrained), then the follow variant's changes at this
# setting with their probe, and parts of them alone (the paper's windows: the probe of Table 1's
# MFCC run is theirs). Each step reuses finished runs and resumes unfinished ones from their last
# checkpoint, so rerunning this continues where it stopped. Work directories go to $OUT (default
# runs/converged_cpu, git-ignored), tables and figures to $RESULTS (default
# experiments/results/converged_cpu). Start it in the background, on idle CPU only:
#   nohup nice -n 19 bash experiments/converged_cpu.sh > runs/converged_cpu/driver.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/.."
py=${PYTHON:-.venv/bin/python}
out=${OUT:-runs/converged_cpu}
results=${RESULTS:-experiments/results/converged_cpu}
table1=mfcc,mfcc_pros,pros,spectro,spectro_pros
common=(--setting converged_cpu --out "$out" --no-progress)
"$py" experiments/table1_features.py "${common[@]}" --results "$results/comparison" --features mfcc
"$py" experiments/fig4_histograms.py "${common[@]}" --results "$results/comparison" --features mfcc \
    --quantity acceleration
rows=(--features "$table1" --seeds 2 --row-seeds mfcc=3)
"$py" experiments/table1_features.py "${common[@]}" --results "$results" "${rows[@]}"
"$py" experiments/fig4_histograms.py "${common[@]}" --results "$results" "${rows[@]}" \
    --quantity acceleration
"$py" experiments/feature_probe.py --index "$results/table1_runs.json" --results "$results"
# The follow variant's changes to the paper's network (README "Following the speech"), at this
# setting: 11-frame windows, the centre taps, the motion-space loss, MFCC c0-c3; 2 seeds.
"$py" experiments/table1_features.py "${common[@]}" --results "$results/follow" --features mfcc \
    --seeds 2 --config.data.context=5 --config.speech.centre_taps=4 \
    --config.speech.loss_space=motion --config.data.mfcc_coefficients=4
"$py" experiments/feature_probe.py --index "$results/follow/table1_runs.json" \
    --results "$results/follow"
# The two changes to the network alone (the paper's 61-frame windows and 26 MFCCs kept): does
# reading the centre frames and the motion-space loss suffice at this size? Proposed, 2 seeds.
"$py" experiments/table1_features.py "${common[@]}" --results "$results/follow_network" \
    --features mfcc --seeds 2 --no-baseline --config.speech.centre_taps=4 \
    --config.speech.loss_space=motion
# The motion-space loss alone at the paper's windows (the run above did not train). Proposed.
"$py" experiments/table1_features.py "${common[@]}" --results "$results/follow_loss" \
    --features mfcc --seeds 2 --no-baseline --config.speech.loss_space=motion
