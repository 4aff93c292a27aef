"""``smoke``: CPU-minutes sizes for the tests (not the paper's)."""

from gesture_jax.variants import paper as parent


def get_config(model: str):
    c = parent.get_config(model)
    c.seeds = 3  # enough for a mean ± std
    c.checkpoint_every = 5  # a resume point within the few epochs
    c.data.context = 15  # 31-frame windows: the synthetic motion leads speech by < 0.5 s
    c.dae.code_size = 40  # small networks train in seconds
    c.dae.epochs = 10
    c.dae.batch_size = 128
    c.speech.hidden = 32
    c.speech.epochs = 30
    c.speech.batch_size = 128
    c.speech.normalize_targets = True  # raw-cm regression needs the paper's 120 epochs
    c.eval.fgd_steps = 200  # the FGD extractor at test size
    return c
