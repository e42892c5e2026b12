"""The offline phases, each a package that reads one artifact and writes the next.

- :mod:`swishbench.pipeline.bake`: a config (``bench_configs/assets/*.toml``) -> per-pose cloth
  simulations -> the **bake file** (one HDF5 per asset; contract:
  :mod:`swishbench.pipeline.bake.bakefile`).
- :mod:`swishbench.pipeline.learn`: the bake file -> PCA, SwishNet, the normal-map
  database, VQ -> the **model file** (one HDF5 per asset; contract:
  :mod:`swishbench.pipeline.learn.model`), and its accuracy on the held-out poses.

The runtime (:mod:`swishbench.backends`, :mod:`swishbench.kernels`) reads the model file;
the rig mathematics every layer shares is :mod:`swishbench.rig`.
"""
