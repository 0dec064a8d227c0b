"""Side-by-side speed measurements that print tables and write JSON (benchmarks/results/)."""
