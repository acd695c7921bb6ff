"""Independent reader for mcr's rerun views: reads an .rrd with rerun's own Python SDK (the same
version as the crate) and prints JSON per entity: whether it has static data, its rows on the
timelines, its components, and, in step order, its `step` and `stamp` times (ns), its scalars (a
list per row), its text-log lines and the sha256 of each EncodedImage blob, for the Rust tests to compare with what mcr published on
DDS and with the episode's own file.

With --jaccard SHARE it also scores, at each step that has both, the drawn Grad-CAM overlay
(`/encoder/crop/gradcam`, heat as alpha) against the drawn mask (`/encoder/crop/mask`, class
ids): the top SHARE of the alpha against the non-zero classes, by the Jaccard index, written
here again from the definition (under `"jaccard"`, in step order).

  python rrd_dump.py FILE.rrd [--jaccard 0.2]
"""
import hashlib
import json
import math
import sys

import pyarrow as pa
from rerun.experimental import RrdReader


def finite(row):
    """A row of scalars with NaN (a value not known at that step) as null: JSON has no NaN."""
    return [None if isinstance(v, float) and math.isnan(v) else v for v in row]


def top_share(values, share):
    keep = min(max(round(len(values) * share), 1), len(values))
    threshold = sorted(values, reverse=True)[keep - 1]
    return [v > 0 and v >= threshold for v in values]


def jaccard(a, b):
    both = sum(1 for x, y in zip(a, b) if x and y)
    either = sum(1 for x, y in zip(a, b) if x or y)
    return both / either if either else None


def buffers(chunk, batch, component):
    """The flat byte buffer of each row of an image component, by step."""
    if component not in batch.schema.names:
        return {}
    steps = batch.column("step").to_pylist()
    out = {}
    for step, cell in zip(steps, batch.column(component).to_pylist()):
        if cell:
            out[step] = bytes(cell[0])
    return out


def main():
    share = float(sys.argv[sys.argv.index("--jaccard") + 1]) if "--jaccard" in sys.argv else None
    heat, masks = {}, {}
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
        if "EncodedImage:blob" in names:
            e.setdefault("blob_sha256", []).extend(hashlib.sha256(b).hexdigest() for b in buffers(chunk, batch, "EncodedImage:blob").values())
        if share is not None and chunk.entity_path == "/encoder/crop/gradcam":
            heat.update(buffers(chunk, batch, "Image:buffer"))
        if share is not None and chunk.entity_path == "/encoder/crop/mask":
            masks.update(buffers(chunk, batch, "SegmentationImage:buffer"))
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
            "scalars": [finite(r[1]) for r in rows if r[1]],
            "texts": [t for r in rows if r[2] for t in r[2]],
            "blob_sha256": e.get("blob_sha256", []),
        }
    if share is not None:
        scores = []
        for step in sorted(set(heat) & set(masks)):
            alpha = heat[step][3::4]
            scores.append(jaccard(top_share(list(alpha), share), [c != 0 for c in masks[step]]))
        out["jaccard"] = scores
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
