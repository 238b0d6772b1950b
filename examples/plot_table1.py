"""
Table I: recursive vs non-recursive analysis
============================================

The paper's Table I: the time to compute the reach sets of one trajectory segment as the run grows longer.
The recursive analysis (Eqn 13, ``safeguard_core.analysis.reach``) starts each segment from the stored set at the end of
the previous one, so its cost per segment stays flat. The earlier non-recursive analysis ([14],
``safeguard_core.analysis.baseline``, kept as the baseline) recomputes from time 0 over the whole run so far
plus the new segment's tail, so its cost grows with every segment.

**Sizes.** A 20-segment run of the built-in ``rover`` scenario, segments around its reference parameters;
rows at segments 1, 5, 10, 15 and 20. Medians of 3 calls per row (45 for the cheap recursive rows), measured
round-robin so that a slow phase of a shared machine hits both columns alike; the benchmark's batched timing
uses 100 candidates. The full benchmark is ``safeguard bench reach``
(7 repeats, a batch of 1 000); absolute times depend on the machine, the ratios much less.
"""

# %%
# Run the benchmark
# -----------------
# ``safeguard bench reach`` calls ``bench_reach``; ``table1`` holds the rows (milliseconds per segment).

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from safeguard_core.experiments.table1 import bench_reach

REPEATS = 3
BATCH = 100

data = bench_reach(repeats=REPEATS, batch=BATCH)
rows = data["table1"]

# %%
# The table
# ---------
# The same rows as a Markdown table (paste it anywhere), with the ratio of the two analyses.

lines = [
    "| segment | recursive [ms] | non-recursive [ms] | non-recursive / recursive |",
    "|--------:|---------------:|-------------------:|--------------------------:|",
]
for r in rows:
    lines.append(
        f"| {r['segment']} | {r['recursive_ms']:.3f} | {r['nonrecursive_ms']:.2f} |"
        f" {r['nonrecursive_ms'] / r['recursive_ms']:.0f}× |"
    )
print("\n".join(lines))
print()
print(
    f"segment 20 / segment 1: recursive {data['recursive_ratio_last_first']:.2f}×,"
    f" non-recursive {data['nonrecursive_ratio_last_first']:.1f}×"
)
print(
    f"one candidate (segment + tail, {data['steps_per_candidate']} steps): {data['single_ms']:.3f} ms;"
    f" {data['batch']} candidates at once: {data['batched_us_per_candidate']:.1f} µs per candidate"
    f" ({data['threads']} kernel threads)"
)

# %%
# The picture
# -----------
# Per-segment time on a logarithmic axis: flat for the recursive analysis, growing with the run's length for
# the non-recursive one.

seg = np.array([r["segment"] for r in rows])
rec = np.array([r["recursive_ms"] for r in rows])
non = np.array([r["nonrecursive_ms"] for r in rows])
fig, ax = plt.subplots(figsize=(8, 4.5), layout="constrained")
w = 1.6
ax.bar(seg - w / 2, rec, w, label="recursive (Eqn 13, this library)", color="tab:blue")
ax.bar(seg + w / 2, non, w, label="non-recursive ([14])", color="tab:red")
ax.set_yscale("log")
ax.set_xticks(seg)
ax.set_xlabel("segment of the run")
ax.set_ylabel("time to analyse the segment [ms]")
ax.set_title(f"Table I: per-segment reach time, median of {REPEATS} calls")
ax.legend()
