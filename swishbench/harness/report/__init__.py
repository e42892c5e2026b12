"""What a user reads: the terminal and Markdown tables of run, sweep, stress and compare,
and the plots."""
