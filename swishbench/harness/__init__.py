"""The harness: what the commands of :mod:`swishbench.cli` measure and report.

On top, one module per command's work: :mod:`.session` (a scene prepared, its artifacts
ensured and its columns measured: ``swishbench run``), :mod:`.sweep`, :mod:`.stress`,
:mod:`.gate` with its :mod:`.gate_worker`, and :mod:`.plan`. Below them, each folder one
role, each importing only the folders after it: :mod:`.report`, :mod:`.stats`,
:mod:`.records`, :mod:`.measure`, :mod:`.scene` (the layers contract in pyproject.toml,
checked by ``lint-imports``).
"""
