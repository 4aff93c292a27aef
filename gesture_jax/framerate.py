"""The frame rate of every feature and motion frame the models see and produce: 20 frames per
second, one frame per 50 ms of audio (the paper's). A module of its own so that the modules that
do not read audio (``motion``, ``metrics``, ``render``, the synthetic corpus, the evaluation's
tables) share the one constant with ``audio`` and ``streaming`` without importing them.
"""

FPS = 20
