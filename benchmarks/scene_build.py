"""Scene build benchmark: build and settle a default pile in each scene, write its outputs,
and time one depth render + point cloud from the scene camera.

    python benchmarks/scene_build.py [--scenes washer sofa basket] [--garments 5] [--json]

Targets on a 2-core CPU: a 5-garment washer pile built, settled and written in <= 60 s;
one depth render + point cloud <= 0.2 s.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--scenes", nargs="+", default=["washer", "sofa", "basket"])
    p.add_argument("--garments", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--renders", type=int, default=5, help="camera frames to time")
    p.add_argument("--arch", default="auto")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)

    import taichi_garment as tg
    from scenes.build import write_outputs
    from scenes.config import get_scene
    from scenes.observe import observation_cloud, render_scene
    from scenes.pile import build_pile

    arch = tg.init(args.arch)
    rows = []
    for name in args.scenes:
        cfg = get_scene(name)
        start = time.perf_counter()
        pile = build_pile(cfg, args.seed, num_garments=args.garments, record_every=2)
        built = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            write_outputs(pile, Path(tmp), max_frames=120)
        written = time.perf_counter()
        camera = cfg.camera.camera()
        x = pile.positions()
        observation_cloud(render_scene(camera, pile.fixture, pile.model, x))  # warm up
        t0 = time.perf_counter()
        for _ in range(args.renders):
            observation_cloud(render_scene(camera, pile.fixture, pile.model, x))
        render_s = (time.perf_counter() - t0) / args.renders
        rows.append(dict(
            scene=name, arch=arch.value, garments=pile.num_garments,
            particles=pile.model.num_particles, attempts=pile.attempts,
            simulated_s=round(pile.sim_time, 2), build_s=round(built - start, 2),
            write_s=round(written - built, 2), total_s=round(written - start, 2),
            render_and_cloud_s=round(render_s, 4),
        ))  # fmt: skip
        if not args.json:
            r = rows[-1]
            print(
                f"{name:7s} {r['garments']} garments {r['particles']:6d} particles "
                f"{r['attempts']} attempt(s): built+settled {r['build_s']:6.1f} s "
                f"({r['simulated_s']} s simulated), written {r['write_s']:4.1f} s, "
                f"total {r['total_s']:6.1f} s; render+cloud {r['render_and_cloud_s'] * 1e3:.0f} ms"
            )
    if args.json:
        print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
