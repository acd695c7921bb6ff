"""The paper table's figures from scripts/paper-table.sh's runs: successes per task and encoder
with Wilson 95 % intervals, what the intervals do and do not separate, the plot, and the
correlation of manipulation centricity with success across encoders: within each task, and of
each encoder's mean over the tasks (the paper's R = 0.93 compares encoders). The correlation over
every cell is printed too, but it mostly measures how hard the tasks are, not the encoders.

usage: paper_table.py OUT_DIR PNG NAME [NAME ...]
  reads OUT_DIR/NAME/TASK/eval/trials.jsonl and OUT_DIR/NAME/TASK/centricity/centricity.json;
  a cell with OUT_DIR/NAME/TASK/refused.txt instead (an int8 encoder its guard refused) shows as
  refused, and its column gets no total
  writes OUT_DIR/table.md and PNG; prints the table
"""
import json
import math
import sys
from pathlib import Path

from PIL import Image, ImageDraw

TASKS = ["lift", "sweep", "rearrange"]
Z = 1.959964  # the normal quantile of a two-sided 95 % interval
# matplotlib's tab10, so that the whole table's eight encoders each get their own colour.
COLOURS = [(127, 127, 127), (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
           (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207)]
LEGEND_ENTRY = 110  # pixels a legend entry takes across
LEGEND_ROW = 18  # pixels a legend row takes down


def wilson(k, n):
    """The Wilson score interval of k successes in n trials, at 95 %."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    centre = (p + Z * Z / (2 * n)) / (1 + Z * Z / n)
    half = Z * math.sqrt(p * (1 - p) / n + Z * Z / (4 * n * n)) / (1 + Z * Z / n)
    return (centre - half, centre + half)


def pearson(xs, ys):
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    sxy = sum((x - mx) * (y - my) for x, y in zip(xs, ys))
    sxx, syy = sum((x - mx) ** 2 for x in xs), sum((y - my) ** 2 for y in ys)
    # Below 1e-12 a spread is rounding (the mean of equal floats need not equal them), not data.
    return sxy / math.sqrt(sxx * syy) if sxx > 1e-12 and syy > 1e-12 else math.nan


def read_cells(out, names, tasks):
    cells = {}
    for name in names:
        for task in tasks:
            trials = out / name / task / "eval" / "trials.jsonl"
            if not trials.exists():
                continue
            rows = [json.loads(line) for line in trials.read_text().splitlines() if line.strip()]
            cent = out / name / task / "centricity" / "centricity.json"
            cells[name, task] = {
                "k": sum(1 for r in rows if r["success"]),
                "n": len(rows),
                "centricity": json.loads(cent.read_text())["mean"] if cent.exists() else None,
            }
    return cells


def centricity_lines(cells, names, tasks):
    """Pearson R of centricity against success across encoders: within each task, over each
    encoder's means across the tasks, and (for contrast) over all cells."""
    def scored(task):
        return [(cells[n, task]["centricity"], cells[n, task]["k"] / cells[n, task]["n"]) for n in names
                if (n, task) in cells and cells[n, task]["centricity"] is not None]

    def line(what, pairs, unit="encoders"):
        if len(pairs) < 3:
            return f"- {what}: {len(pairs)} {unit} with centricity, too few for a correlation"
        r = pearson([p[0] for p in pairs], [p[1] for p in pairs])
        if math.isnan(r):
            return f"- {what}: centricity or success the same in all {len(pairs)} {unit}, no correlation"
        return f"- {what}: R = {r:.2f} over {len(pairs)} {unit}"

    out = [line(task, scored(task)) for task in tasks]
    # Only encoders measured on every task, so that each mean is over the same tasks.
    full = [n for n in names if all((n, t) in cells and cells[n, t]["centricity"] is not None for t in tasks)]
    means = [(sum(cells[n, t]["centricity"] for t in tasks) / len(tasks),
              sum(cells[n, t]["k"] for t in tasks) / sum(cells[n, t]["n"] for t in tasks)) for n in full]
    out.append(line("each encoder's mean over the tasks", means))
    every = [p for t in tasks for p in scored(t)]
    out.append(line("every cell (this mostly measures the tasks, not the encoders)", every, "cells"))
    return out


def separated(a, b):
    """Whether two intervals do not overlap."""
    return a[1] < b[0] or b[1] < a[0]


def plot(path, cells, names, tasks):
    w, bottom, left = 220 * len(tasks) + 80, 60, 60
    # The legend wraps at the plot's width, in rows above the bars.
    per_row = max(1, (w - left) // LEGEND_ENTRY)
    top = 14 + LEGEND_ROW * math.ceil(len(names) / per_row)
    h = 390 + top
    img = Image.new("RGB", (w, h), "white")
    d = ImageDraw.Draw(img)
    y = lambda share: h - bottom - share * (h - bottom - top)
    for tick in range(0, 11, 2):
        d.line([(left, y(tick / 10)), (w - 10, y(tick / 10))], fill=(230, 230, 230))
        d.text((10, y(tick / 10) - 6), f"{tick * 10}%", fill="black")
    group = (w - left - 10) / len(tasks)
    bar = group * 0.8 / len(names)
    for t, task in enumerate(tasks):
        d.text((left + t * group + group / 2 - 20, h - bottom + 25), task, fill="black")
        for i, name in enumerate(names):
            c = cells.get((name, task))
            if c is None:
                continue
            x0 = left + t * group + group * 0.1 + i * bar
            d.rectangle([x0, y(c["k"] / c["n"]), x0 + bar * 0.85, y(0)], fill=COLOURS[i % len(COLOURS)])
            lo, hi = wilson(c["k"], c["n"])
            xc = x0 + bar * 0.425
            d.line([(xc, y(lo)), (xc, y(hi))], fill="black", width=2)
            for yy in (y(lo), y(hi)):
                d.line([(xc - 4, yy), (xc + 4, yy)], fill="black", width=2)
    for i, name in enumerate(names):
        x, yy = left + (i % per_row) * LEGEND_ENTRY, 8 + LEGEND_ROW * (i // per_row)
        d.rectangle([x, yy, x + 12, yy + 12], fill=COLOURS[i % len(COLOURS)])
        d.text((x + 16, yy), name, fill="black")
    img.save(path)


def main():
    if len(sys.argv) < 4:
        raise SystemExit(__doc__)
    out, png, names = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3:]
    tasks = [t for t in TASKS if any((out / n / t / "eval" / "trials.jsonl").exists() for n in names)]
    refused = {(n, t) for n in names for t in tasks if (out / n / t / "refused.txt").exists()}
    cells = read_cells(out, names, tasks)
    counts = {key: (c["k"], c["n"]) for key, c in cells.items()}
    for name in names:
        # A total only over every task of the table: a missing cell would make it look worse.
        if all((name, t) in cells for t in tasks):
            counts[name, "total"] = tuple(sum(counts[name, t][i] for t in tasks) for i in (0, 1))
    lines = ["| task | " + " | ".join(names) + " |", "| --- |" + " --- |" * len(names)]
    for task in tasks + ["total"]:
        row = []
        for name in names:
            if (name, task) not in counts:
                row.append("refused by the int8 guard" if (name, task) in refused else "–")
                continue
            k, n = counts[name, task]
            lo, hi = wilson(k, n)
            row.append(f"{k} / {n} ({lo * 100:.0f}–{hi * 100:.0f} %)")
        lines.append(f"| {task} | " + " | ".join(row) + " |")
    lines.append("")
    lines.append("Wilson 95 % intervals. Pairs the intervals separate (no overlap):")
    pairs = []
    for task in tasks + ["total"]:
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                ca, cb = counts.get((a, task)), counts.get((b, task))
                if ca and cb and separated(wilson(*ca), wilson(*cb)):
                    pairs.append(f"{task}: {a} {ca[0]}/{ca[1]} vs {b} {cb[0]}/{cb[1]}")
    lines += [f"- {p}" for p in pairs] or ["- none: every difference in this table is inside the intervals"]
    lines += ["", "Centricity (policy target) against success, Pearson R across encoders (the paper: 0.93):"]
    lines += centricity_lines(cells, names, tasks)
    text = "\n".join(lines) + "\n"
    (out / "table.md").write_text(text)
    plot(png, cells, names, tasks)
    print(text, end="")


if __name__ == "__main__":
    main()
