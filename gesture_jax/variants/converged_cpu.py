"""``converged_cpu``: ``paper_cpu`` with the speech stage trained until its dev loss stops
improving instead of for a fixed budget, on :data:`CONVERGED_CPU_CORPUS` (15.2 min of synthetic
training speech; the paper: 2.9 h of Takeuchi recordings).

Why each value: docs/training.md (the CPU schedules). Results:
``experiments/results/converged_cpu/table1.md``.
"""

from gesture_jax.variants import paper_cpu as parent

# the most optimiser steps per second on 2 cores (the raw-cm baseline target needs steps)
CONVERGED_CPU_BATCH = 32
CONVERGED_CPU_BATCHING = "windows"  # runs batching needs batch ≥ 128 for its quality
CONVERGED_CPU_PATIENCE = 5  # epochs without a better dev loss for any seed
CONVERGED_CPU_EPOCH_CAP = 100  # a bound for the patience, not a budget
# the synthetic corpus experiments/table1_features.py --setting converged_cpu writes
CONVERGED_CPU_CORPUS = dict(utterances=136, seed=0, dev_fraction=0.1, test_fraction=0.2)


def get_config(model: str):
    c = parent.get_config(model)  # 3 seeds, and a checkpoint (the stopping check) every epoch
    c.speech.batch_size = CONVERGED_CPU_BATCH  # paper: 2048
    c.speech.batching = CONVERGED_CPU_BATCHING  # the paper's i.i.d. windows
    c.speech.epochs = CONVERGED_CPU_EPOCH_CAP  # paper: 120 fixed; here only the cap
    c.speech.patience = CONVERGED_CPU_PATIENCE  # paper: none (best-by-dev after 120 epochs)
    return c
