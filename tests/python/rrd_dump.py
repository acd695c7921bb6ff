"""Independent reader for mcr's rerun views: reads an .rrd with rerun's own Python SDK (the same
version as the crate) and prints JSON per entity: whether it has static data, its rows on the
timelines, its components, and, in step order, its `step` and `stamp` times (ns), its scalars (a
list per row) and its text-log lines, for the Rust tests to compare with what mcr published on
DDS and with the episode's own file.

  python rrd_dump.py FILE.rrd
"""
import json
import sys

import pyarrow as pa
from rerun.experimental import RrdReader


def main():
    entities = {}
    for chunk in RrdReader(sys.argv[1]).stream():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        e = entities.setdefault(chunk.entity_path, {"static": False, "rows": 0, "components": set(), "by_step": []})
        e["components"].update(n for n in names if ":" in n)
        if chunk.is_static:
            e["static"] = True
            continue
        e["rows"] += chunk.num_rows
        steps = batch.column("step").to_pylist() if "step" in names else [None] * chunk.num_rows
        stamps = batch.column("stamp").cast(pa.int64()).to_pylist() if "stamp" in names else [None] * chunk.num_rows
        scalars = batch.column("Scalars:scalars").to_pylist() if "Scalars:scalars" in names else [None] * chunk.num_rows
        texts = batch.column("TextLog:text").to_pylist() if "TextLog:text" in names else [None] * chunk.num_rows
        e["by_step"] += list(zip(steps, scalars, texts, stamps))
    out = {}
    for path, e in entities.items():
        rows = sorted(e["by_step"], key=lambda r: -1 if r[0] is None else r[0])
        out[path] = {
            "static": e["static"],
            "rows": e["rows"],
            "components": sorted(e["components"]),
            "steps": [r[0] for r in rows],
            "stamps": [r[3] for r in rows],
            "scalars": [r[1] for r in rows if r[1]],
            "texts": [t for r in rows if r[2] for t in r[2]],
        }
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
