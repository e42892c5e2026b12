"""What the measurements say: comparisons with intervals and verdicts, cost fits, Pareto
fronts."""
