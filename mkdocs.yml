site_name: swishbench
site_description: >-
  EA's Swish neural cloth deformer as one pipeline on interchangeable compute backends,
  measured per stage and per player, with the accuracy each choice buys.
docs_dir: docs

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - toc.follow
    - search.highlight
    - content.code.copy

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - toc:
      permalink: true

plugins:
  - search
  # The reference pages that follow the code (CLI, scene TOML, config, JSON schemas,
  # backend contract, backends, tolerances) are written at build time by this script.
  - gen-files:
      scripts:
        - docs/gen_reference.py

# The generator script and the README draft live in docs/ but are not pages of the site.
exclude_docs: |
  gen_reference.py

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - User guide:
      - Scenes: guide/scenes.md
      - Measuring: guide/measuring.md
      - The speed/accuracy trade: guide/trade.md
      - Stress: guide/stress.md
      - Compare and gate: guide/compare-and-gate.md
      - History: guide/history.md
      - The bake: guide/bake.md
      - Learning: guide/learning.md
      - Dynamics: guide/dynamics.md
      - Backends and plugins: guide/backends.md
      - The pytest plugin: guide/pytest-plugin.md
      - The GPU: guide/gpu.md
  - Reference:
      - reference/index.md
      - Command line: reference/cli.md
      - Scene TOML: reference/scene.md
      - Bake and learn config: reference/config.md
      - Result JSON schemas: reference/schemas.md
      - Bake file: reference/bake-file.md
      - Model file: reference/model-file.md
      - Backend contract: reference/backend-contract.md
      - Built-in backends: reference/backends.md
      - Tolerances: reference/tolerances.md
  - Developer notes:
      - Architecture: dev/architecture.md
      - Methodology: dev/methodology.md
      - Kernel notes: dev/kernels.md
      - The GPU machine: dev/gpu-machine.md
