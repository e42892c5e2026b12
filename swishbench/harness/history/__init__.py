"""Performance history: the results store, backfill, series and step detection, the dashboard, exports."""
