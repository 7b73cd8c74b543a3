"""`valve sweep`: the law studied over thousands of simulated conditions (docs/sweep.md).

spec (the TOML file, checked), design (the conditions), engine (batched and per-trial), metrics (a row),
results (parts, results.parquet, sweep.json), executor (a local pool or a Dask cluster), figures (and summary.md).
"""
