"""The cell service: config, jobs, journal, zenoh API, CLI, benchmarks and reports."""
