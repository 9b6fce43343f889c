"""Garment generation benchmark: wall time of ``make_garment`` per category at the default
resolution (best of ``--repeats`` runs, seeds 0..repeats-1), with particle/triangle counts.

``--json`` prints one JSON list instead of the table.

    python benchmarks/garment_gen.py [--repeats 3] [--resolution-scale 1.0] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

if "--json" in sys.argv:
    # Taichi prints a banner to stdout on import; keep --json output parseable.
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")

from taichi_garment.garments import GarmentCategory, make_garment, spec  # noqa: E402


def run(repeats: int, scale: float) -> list[dict]:
    rows = []
    for cat in GarmentCategory:
        h = spec(cat).default_resolution * scale
        times, mesh = [], None
        for seed in range(repeats):
            t0 = time.perf_counter()
            mesh = make_garment(cat, seed=seed, resolution=h)
            times.append(time.perf_counter() - t0)
        rows.append(
            {
                "category": cat.value,
                "resolution_m": h,
                "best_s": min(times),
                "mean_s": sum(times) / len(times),
                "particles_last_seed": mesh.num_particles,
                "triangles_last_seed": mesh.num_triangles,
                "repeats": repeats,
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs per category (seeds)")
    parser.add_argument(
        "--resolution-scale", type=float, default=1.0, help="multiply each default edge length"
    )
    parser.add_argument("--json", action="store_true", help="print a JSON list")
    args = parser.parse_args()
    if args.repeats < 1 or not args.resolution_scale > 0:
        parser.error("--repeats must be >= 1 and --resolution-scale > 0")
    rows = run(args.repeats, args.resolution_scale)
    if args.json:
        print(json.dumps(rows, indent=1))
        return
    print(
        f"{'category':<11}{'edge m':>8}{'best ms':>9}{'mean ms':>9}{'particles':>11}"
        f"{'triangles':>11}"
    )
    for r in rows:
        print(
            f"{r['category']:<11}{r['resolution_m']:>8.4f}{1e3 * r['best_s']:>9.1f}"
            f"{1e3 * r['mean_s']:>9.1f}{r['particles_last_seed']:>11}"
            f"{r['triangles_last_seed']:>11}"
        )


if __name__ == "__main__":
    main()
