"""The per-terrain tables: BO-POMDP minus each baseline on RMSE, WRMSE and MNLL, paired
over the same start poses, from the sweep.json of `bopomdp experiment --sweep` runs with one
cell per terrain (README, "Terrains nobody tuned for"; docs/terrains.md).

Run: .venv/bin/python docs/terrain_table.py SWEEP_DIR [SWEEP_DIR ...] > docs/terrains.md

Each cell is mean ± 95 % half-width (Student t); "better" or "worse" where the interval
excludes 0, and a count at the end of how often each holds per baseline and metric.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flight.experiments.outputs import (  # noqa: E402
    display_name,
    format_difference,
    interval_verdict,
)

METRICS = {"rmse": "RMSE, m", "wrmse": "WRMSE, m", "mnll": "MNLL, nats"}


def rows_of(folders: list[Path]) -> list[tuple[str, str, dict]]:
    """(cell, terrain, paired) per cell of the sweeps, in their order."""
    out = []
    for folder in folders:
        doc = json.loads((folder / "sweep.json").read_text())
        terrains = {r["cell"]: r["terrain"] for r in doc["rows"]}
        for cell, entry in doc["claims"].items():
            out.append((cell, terrains[cell], entry.get("paired", {})))
    return out


def main(folders: list[Path]) -> str:
    rows = rows_of(folders)
    baselines = [k.removeprefix("bopomdp_vs_") for k in rows[0][2]]
    lines = []
    counts = {}
    for metric, title in METRICS.items():
        lines += [f"### BO-POMDP minus each baseline: {title}", "",
                  "| terrain | trials | " + " | ".join(display_name(b) for b in baselines)
                  + " |", "| --- | --- | " + " | ".join("---" for _ in baselines) + " |"]
        for _, terrain, paired in rows:
            cells = []
            for b in baselines:
                e = paired[f"bopomdp_vs_{b}"][f"{metric}_diff"]
                v = interval_verdict(e)
                counts[(metric, b, v)] = counts.get((metric, b, v), 0) + 1
                cells.append(format_difference(e))
            n = paired[f"bopomdp_vs_{baselines[0]}"]["n"]
            lines.append(f"| {terrain} | {n} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["### How often", "", "| metric | " + " | ".join(
        f"vs {display_name(b)}: better / worse" for b in baselines) + " |",
        "| --- | " + " | ".join("---" for _ in baselines) + " |"]
    for metric, title in METRICS.items():
        lines.append(f"| {title} | " + " | ".join(
            f"{counts.get((metric, b, 'better'), 0)} / {counts.get((metric, b, 'worse'), 0)}"
            for b in baselines) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit("usage: terrain_table.py SWEEP_DIR [SWEEP_DIR ...]")
    sys.stdout.write(main([Path(a) for a in sys.argv[1:]]))
