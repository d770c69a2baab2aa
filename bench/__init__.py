"""StripCal benchmarks (not tests): ``python -m bench.run [--quick]``; see bench/run.py."""
