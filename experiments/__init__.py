"""experiments: the runs users launch (the `rmjax` command line, sweeps, reports, benchmarks)."""
