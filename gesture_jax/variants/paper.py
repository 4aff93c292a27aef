"""The paper's configuration (Kucherenko et al., IVA 2019, Sec. 4), the root of every variant.

Sources in the comments: "paper" = the paper; "code" = the authors' published code at its IVA'19
commit (``shared/reference/original-implementation.md``), where the ``iva19_code`` variant takes
its values from. The feature kinds (``data.features``) are this config's variants.
"""

from __future__ import annotations

import ml_collections

MFCC_COEFFICIENTS = 26  # python_speech_features' numcep as the authors called it


def get_config(model: str, features: str = "mfcc") -> ml_collections.ConfigDict:
    """The paper's config for ``model`` ("proposed" or "baseline") on speech ``features``."""
    c = ml_collections.ConfigDict()
    c.model = model  # "proposed" (DAE + SpeechE) or "baseline" (speech → pos+vel)
    c.seeds = 5  # paper: mean ± std over five re-trainings, vmapped together
    c.seed = 0  # base PRNG seed; seed k uses fold_in(PRNGKey(seed), k)
    c.checkpoint_every = 10  # epochs per compiled chunk and per checkpoint

    c.data = ml_collections.ConfigDict()
    c.data.root = ""  # dataset folder (required)
    c.data.layout = "generic"  # generic (NAME.wav + NAME.bvh), takeuchi, trinity
    c.data.split_file = ""  # JSON {"train","dev","test"} lists; "" → root/split.json or ratio split
    c.data.dev_fraction = 0.1  # ratio split (generic/trinity without a split file)
    c.data.test_fraction = 0.1  # ratio split
    c.data.split_seed = 0  # ratio split shuffle seed
    c.data.features = features  # speech features (paper Table 1 rows)
    c.data.faithful_mfcc = True  # reproduce the authors' python_speech_features quirks
    c.data.mfcc_coefficients = MFCC_COEFFICIENTS  # MFCCs kept, c0 … c(K-1); paper: 26
    # MFCC c0 relative to a causal running level (audio.relative_c0): the same features at any
    # gain, offline and streamed; MFCC features only. Paper: absolute c0 (False)
    c.data.level_relative = False
    c.data.augment_noise = False  # code: train audio duplicated with white noise (vol 0.01)
    c.data.context = 30  # paper: 30 past + current + 30 future frames = 61
    # future frames per window (latency: future_context / 20 s); -1 = data.context (the paper)
    c.data.future_context = -1
    # (the frame rate is not a field: features and motion are always at audio.FPS = 20, the paper's)
    c.data.resample = "uniform"  # motion → 20 fps: uniform interpolation, or "delete" (code)
    c.data.root_translation = False  # code: root translation ignored (root fixed at its offset)
    c.data.workers = 0  # feature-extraction worker processes (0 = in-process)
    c.data.max_length_mismatch_s = 1.0  # warn when audio and motion lengths differ by more

    c.dae = ml_collections.ConfigDict()
    c.dae.code_size = 325  # paper Sec. 4.2: 325 best on validation
    c.dae.epochs = 20  # paper
    c.dae.batch_size = 128  # paper
    c.dae.learning_rate = 1e-3  # paper
    c.dae.noise_std = 0.05  # paper: × each feature's std
    c.dae.noise_scope = "per_feature"  # paper: per feature; code: "global" (one scalar std)
    c.dae.input_dropout = 0.0  # code: keep 0.9 on the input of both layers → 0.1
    c.dae.init = "glorot"  # code: "iva19_code" = U(±2·sqrt(6/(fan_in+fan_out)))
    c.dae.loss_units = "normalized"  # code: "denormalized" (MSE in cm after de-normalizing)
    c.dae.weight_decay = 0.0  # code: 0.5 · Σ‖W‖²/2 added to the loss
    c.dae.adam_eps = 1e-7  # Keras Adam epsilon

    c.speech = ml_collections.ConfigDict()
    c.speech.hidden = 256  # paper: FC and GRU width 256
    c.speech.dropout = 0.1  # paper
    c.speech.gate = "sigmoid"  # Keras 2.3 GRU recurrent activation (2.2: "hard_sigmoid")
    c.speech.epochs = 120  # paper; with a patience, the cap
    # Early stopping: end the stage once no seed's dev loss has improved for this many epochs
    # (checked after every chunk of checkpoint_every epochs; best-by-dev parameters are kept
    # either way). 0 = off: always speech.epochs epochs (the paper).
    c.speech.patience = 0
    c.speech.batch_size = 2048  # paper
    c.speech.learning_rate = 1e-3  # paper
    c.speech.adam_eps = 1e-7  # Keras Adam epsilon
    c.speech.use_best_dae = True  # encode targets with the best-validation DAE parameters
    c.speech.input_norm = False  # standardise input features (BatchNorm statistics); paper: no
    c.speech.centre_taps = 0  # head also reads the centre frame + k-1 next projections; paper: 0
    c.speech.loss_space = "code"  # proposed: loss on the DAE codes (paper) or "motion" (decoded)
    c.speech.normalize_targets = False  # baseline: regress normalized pos+vel (paper/code: raw cm)
    # Training batches: "windows" = i.i.d. 61-frame windows (paper); "runs" = batch_size /
    # run_length runs of run_length consecutive windows, per-frame layers once per distinct frame
    # (faster, different batch statistics: docs/training.md, docs/performance.md)
    c.speech.batching = "windows"
    c.speech.run_length = 64  # "runs": consecutive windows per run; must divide batch_size

    c.eval = ml_collections.ConfigDict()
    c.eval.use_best = True  # evaluate best-validation parameters (else the final ones)
    c.eval.histogram_width = 0.05  # code: bins arange(0, 1 + w, w) cm/frame
    c.eval.fgd_steps = 2000  # FGD feature extractor training steps
    c.eval.batch_frames = 4096  # frames per inference batch
    return c
