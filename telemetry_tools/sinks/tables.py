"""Result tables (pandas DataFrames) to CSV and Parquet, atomically, with their inputs recorded.

- CSV: the first line is a comment ``# telemetry_tools: {JSON}`` holding the parameters (inputs,
  hyper-parameters, provenance); the rest is a plain CSV with full float precision, so
  ``pandas.read_csv(path, comment="#")`` or :func:`read_table` read back the same numbers.
- Parquet: the same JSON under the schema metadata key ``telemetry_tools``.

Both refuse to overwrite without ``force`` and rename into place only when complete.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from telemetry_tools.errors import TTError
from telemetry_tools.fileio import atomic_path
from telemetry_tools.serialize import jsonable  # noqa: F401  (re-exported)

META_KEY = "telemetry_tools"
CSV_PREFIX = f"# {META_KEY}: "


def write_csv(df: Any, path: str | Path, params: dict[str, Any] | None = None,
              force: bool = False) -> Path:
    """Write ``df`` as CSV with a one-line JSON comment header of ``params``."""
    header = CSV_PREFIX + json.dumps(jsonable(params or {}), sort_keys=True) + "\n"
    with atomic_path(path, force=force, suffix=".csv") as tmp:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            fh.write(header)
            df.to_csv(fh, index=False, float_format=None)
    return Path(path)


def write_parquet(df: Any, path: str | Path, params: dict[str, Any] | None = None,
                  force: bool = False) -> Path:
    """Write ``df`` as Parquet with ``params`` as JSON in the schema metadata."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    meta = dict(table.schema.metadata or {})
    meta[META_KEY.encode()] = json.dumps(jsonable(params or {}), sort_keys=True).encode()
    table = table.replace_schema_metadata(meta)
    with atomic_path(path, force=force, suffix=".parquet") as tmp:
        pq.write_table(table, str(tmp))
    return Path(path)


def write_table(df: Any, path: str | Path, params: dict[str, Any] | None = None,
                force: bool = False) -> Path:
    """Write by suffix: ``.csv`` or ``.parquet`` / ``.pq``."""
    suffix = Path(path).suffix.lower()
    if suffix == ".csv":
        return write_csv(df, path, params, force)
    if suffix in (".parquet", ".pq"):
        return write_parquet(df, path, params, force)
    raise TTError(f"cannot tell the table format of {path}; name it .csv or .parquet")


def read_table(path: str | Path) -> tuple[Any, dict[str, Any]]:
    """Read a table written by :func:`write_table` (or any CSV / Parquet): ``(df, params)``."""
    import pandas as pd

    p = Path(path)
    if not p.exists():
        raise TTError(f"table {p} does not exist; write one with tt grid -o PREFIX")
    suffix = p.suffix.lower()
    try:
        if suffix in (".parquet", ".pq"):
            import pyarrow.parquet as pq

            table = pq.read_table(str(p))
            raw = (table.schema.metadata or {}).get(META_KEY.encode())
            params = json.loads(raw.decode()) if raw else {}
            return table.to_pandas(), params
        if suffix != ".csv":
            raise TTError(f"cannot tell the table format of {p}; give a .csv or .parquet file")
        params: dict[str, Any] = {}
        skip = 0
        with open(p, encoding="utf-8") as fh:
            for line in fh:
                if not line.startswith("#"):
                    break
                skip += 1
                if line.startswith(CSV_PREFIX):
                    params = json.loads(line[len(CSV_PREFIX):])
        return pd.read_csv(p, skiprows=skip), params
    except TTError:
        raise
    except (OSError, ValueError, json.JSONDecodeError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise TTError(f"cannot read table {p}: {first}") from None
    except Exception as exc:  # pyarrow's own errors: keep the message to one line
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise TTError(f"cannot read table {p}: {first}") from None
