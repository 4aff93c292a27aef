"""``sampled``: ``follow`` plus the ``sampling`` group of the sampled model
(:mod:`gesture_jax.sampling`): a flow in MotionE's code space replaces the speech stage; its speech
encoder takes ``speech``'s sizes and windows. Proposed model only.

Results: ``experiments/results/sampled_demo/sampled_demo.md``.
"""

import ml_collections

from gesture_jax.variants import follow as parent

MODELS = ("proposed",)  # the DAE's code space is the flow's


def with_sampling(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """``c`` (a proposed-model config) plus the ``sampling`` group, in place."""
    s = c.sampling = ml_collections.ConfigDict()
    s.method = "flow"  # rectified flow (conditional flow matching) in MotionE's code space
    s.chunk = 4  # frames sampled jointly per flow sample (0.2 s at 20 fps)
    s.previous = 4  # generated frames before a chunk that condition it
    s.cond = 32  # per-frame speech encoding width (the SpeechE-like encoder's output)
    s.hidden = 256  # velocity MLP width
    s.blocks = 3  # residual blocks of the velocity MLP
    s.offsets = "pca"  # the flow's space: a chunk's offsets whitened as a whole (flow_training.py)
    s.previous_noise = 0.1  # std of the noise on the conditioning codes in training (std units)
    s.steps = 2  # Euler steps per chunk (1 = the conditional mean); chosen by sampled_demo
    s.temperature = 0.8  # the starting noise's std (1 = the flow's N(0, I)); temperature.md
    s.epochs = 150  # the dev loss still falls at the speech stage's 80 (sampled_demo)
    s.patience = c.speech.patience  # 0 = off
    s.batch_size = c.speech.batch_size  # chunks per optimiser step
    s.learning_rate = 1e-3
    return c


def get_config(model: str):
    return with_sampling(parent.get_config(model))
