"""The learning phase: reads the bake file, writes the model file.

- Contract: :mod:`.model` (the model file the runtime loads: numpy and h5py only).
- :mod:`.fit`: PCA of the offsets, SwishNet (torch), the normal-map database and VQ.
- :mod:`.train`: orchestration (bake if missing -> fit -> model file -> evaluation), and
  the model cache.
- :mod:`.evaluate`: accuracy of a model against its bake on the held-out poses.
"""
