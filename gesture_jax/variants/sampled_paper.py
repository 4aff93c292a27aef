"""``sampled_paper``: the sampled model at the paper's sizes (code 325, width 256, 61-frame
windows): ``converged_cpu`` with a larger ``sampling`` group than ``sampled``'s."""

from gesture_jax.variants import converged_cpu as parent
from gesture_jax.variants import sampled

MODELS = sampled.MODELS  # a proposed-model variant, as sampled


def get_config(model: str):
    c = sampled.with_sampling(parent.get_config(model))
    c.sampling.cond = 256  # SpeechE's width
    c.sampling.hidden = 1024  # a velocity MLP to match
    c.sampling.blocks = 4
    return c
