"""The harness: `swishbench run` and `swishbench plan` over scene specs."""
