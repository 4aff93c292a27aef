"""The baseline system's configuration: `--config configs/baseline.py:VARIANT`.

VARIANT (default mfcc) is one of `gesture_jax.config.VARIANTS`: a speech feature kind (the paper's
Table 1 rows) or a file of `gesture_jax/variants/` (docs/training.md).
"""

from gesture_jax import config


def get_config(variant: str = "mfcc"):
    return config.get_config("baseline", variant)
