"""``iva19_code``: the paper's config with the authors' code values where they differ from it
(``shared/reference/original-implementation.md``)."""

from gesture_jax.variants import paper as parent


def get_config(model: str):
    c = parent.get_config(model)
    c.data.augment_noise = True  # code: train audio duplicated with white noise
    c.data.resample = "delete"  # code: motion to 20 fps by deleting frames
    c.speech.batch_size = 2056  # code
    c.speech.epochs = 100  # code
    c.dae.input_dropout = 0.1  # code: keep_prob 0.9
    c.dae.noise_scope = "global"  # code: one scalar noise std
    c.dae.init = "iva19_code"  # code: its own uniform initialiser
    c.dae.loss_units = "denormalized"  # code: reconstruction MSE in cm
    c.dae.weight_decay = 0.5  # code
    c.dae.learning_rate = 1e-4  # code
    return c
