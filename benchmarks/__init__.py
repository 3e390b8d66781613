"""Benchmarks: each `benchmarks/<name>.py` has a `main()` that prints its figures against a baseline
measured in the same run. `python -m benchmarks [NAME ...]` runs them (all by default)."""
