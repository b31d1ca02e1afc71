#!/usr/bin/env python3
"""Rewrites tpp's shards the way people do, with other tools, for `tests/it/interop.rs`:

    interop_write.py SHARDS_DIR OUT_DIR  ->  writes OUT_DIR/{duckdb,polars,pandas}.parquet,
                                            prints {"rows": {...}} on stdout

- duckdb.parquet: `COPY (SELECT * ... WHERE ...) TO` — DuckDB's own writer (variable-length
  lists, no tpp metadata), with a filter that drops one row;
- polars.parquet: `pl.read_parquet(...).write_parquet(...)` (large lists? polars decides);
- pandas.parquet: a pandas round trip (lists become numpy arrays and back, via pyarrow).
"""
import glob
import json
import sys

import duckdb
import pandas as pd
import polars as pl

shards, out = sys.argv[1], sys.argv[2]
files = sorted(glob.glob(f"{shards}/*.parquet"))
pattern = f"{shards}/*.parquet"
con = duckdb.connect()
first = con.execute(f"SELECT min(key) FROM '{pattern}'").fetchone()[0]
con.execute(
    f"COPY (SELECT * FROM '{pattern}' WHERE key <> '{first}' ORDER BY key) "
    f"TO '{out}/duckdb.parquet' (FORMAT parquet)"
)
pl.read_parquet(files).write_parquet(f"{out}/polars.parquet")
pd.concat([pd.read_parquet(f) for f in files]).to_parquet(f"{out}/pandas.parquet", index=False)
rows = {
    name: con.execute(f"SELECT count(*) FROM '{out}/{name}.parquet'").fetchone()[0]
    for name in ("duckdb", "polars", "pandas")
}
types = {
    name: str(con.execute(f"DESCRIBE SELECT pose FROM '{out}/{name}.parquet'").fetchone()[1])
    for name in ("duckdb", "polars", "pandas")
}
print(json.dumps({"rows": rows, "pose_types": types, "source_rows": len(pl.read_parquet(files))}))
