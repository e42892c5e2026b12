"""How it is measured: timers, calibration, device memory, rooflines, accuracy against the
float64 reference, the memory model, and the columns' interleaved rounds."""
