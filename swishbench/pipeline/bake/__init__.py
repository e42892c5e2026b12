"""The bake phase: reads a config, writes the bake file.

- Contract: :mod:`.bakefile` (the HDF5 layout, atomic shards, resume).
- The job: :mod:`.job` (poses -> batches -> solver -> committed shards -> one file per
  asset) and the executor protocol; executors plug in from their own side
  (:mod:`.executors` picks one by name: ``local`` or :mod:`.dask_executor`).
- What a bake is made of: :mod:`.asset` (one asset's fixed set-up), :mod:`.garment`,
  :mod:`.colliders`, :mod:`.cloth` (the XPBD model), :mod:`.poses`, :mod:`.simulate` (the
  transition protocol and the targets), :mod:`.normalmap` (the baked normal maps).
- :mod:`.export`: a bake as meshes and images for a person to look at.
"""
