"""``follow``: the demo's model, ``smoke`` sizes changed to follow the speech.

Why each change, and what it does: docs/following-the-speech.md; results:
``experiments/results/follows_ablation/ablation.md``.
"""

from gesture_jax.variants import smoke as parent


def get_config(model: str):
    c = parent.get_config(model)
    c.data.context = 5  # 11-frame windows: the GRU's last state 5 frames past the centre
    c.speech.centre_taps = 4  # the head reads the centre frame and the 3 after directly
    c.speech.epochs = 80  # the dev loss still falls at smoke's epochs on the demo corpus
    c.speech.loss_space = "motion"  # proposed: SpeechE trained through the frozen MotionD
    c.data.mfcc_coefficients = 4  # c0-c3: the higher MFCCs describe the synthetic voice's timbre
    return c
