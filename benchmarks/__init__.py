"""gesture-jax's speed and memory benchmarks and their PyTorch peers (not part of the package).

Run from the repository root: ``python -m benchmarks [--quick] [--out FILE.json]
[--only train,seeds,...]``; one JSON object on stdout (PyTorch from the ``[bench]`` extra). Every
figure with a target is a ratio of two things run side by side in one process tree, alternated,
medians of the repeats: the development machine is shared, so its absolute speed moves with the
load (``machine.load_avg_start`` / ``load_avg_end`` record it). Sections: ``training`` (with
``torch_peers``), ``runs_batching`` (the quality of runs against i.i.d. windows), ``seeds``,
``inference`` (generation, per-frame sharing, streaming), ``features`` (feature kinds, a whole
corpus); ``suite`` puts them together.
"""
