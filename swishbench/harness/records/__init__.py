"""The result files: their JSON schemas, and reading them (swishbench run/sweep files and
pytest-benchmark's) into one form."""
