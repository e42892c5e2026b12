"""What is measured: the scene TOML's model, its sweep axes, the players it builds and the
artifacts (bakes and models) it needs."""
