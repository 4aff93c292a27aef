"""``paper_cpu``: the paper's architecture, losses, windows and DAE schedule on a CPU-sized speech
schedule (one paper-size SpeechE run, ≈ 12,000 steps at batch 2048, is GPU work).

Results: ``experiments/results/paper_cpu/learning_curve.md``.
"""

from gesture_jax.variants import paper as parent

PAPER_CPU_BATCH = 32  # small batches: more optimiser steps per sample
PAPER_CPU_STEPS = 500  # optimiser steps per speech run
# the epochs that give PAPER_CPU_STEPS on 5 minutes of training speech (6,000 frames at 20 fps)
PAPER_CPU_EPOCHS = round(PAPER_CPU_STEPS * PAPER_CPU_BATCH / 6000)


def get_config(model: str):
    c = parent.get_config(model)
    c.seeds = 3  # paper: 5 re-trainings; CPU time
    c.checkpoint_every = 1  # epochs are few and long: a resume point every epoch
    c.speech.batch_size = PAPER_CPU_BATCH  # paper: 2048
    c.speech.epochs = PAPER_CPU_EPOCHS  # paper: 120 (the learning curve rescales it per corpus)
    return c
