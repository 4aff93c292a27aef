"""The baseline system's configuration: `--config configs/baseline.py:VARIANT`.

Variants: mfcc (default), pros, spectro, mfcc_pros, spectro_pros, mfcc_spectro, mfcc_spectro_pros
(speech features, paper Table 1), iva19_code (the authors' code values), paper_cpu (the paper's
architecture, a CPU-sized schedule), converged_cpu (the paper's architecture trained to a dev-loss
patience on a CPU), smoke (tiny, for tests and the CPU demo). Every field, its
value and its source are listed in `gesture_jax/config.py`.
"""

from gesture_jax import config


def get_config(variant: str = "mfcc"):
    return config.get_config("baseline", variant)
