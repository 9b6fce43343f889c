"""Affordance-network speed on this machine: inference latency for one cloud and training
throughput, with the paper's PointNet++ sizes.

    python benchmarks/affordance.py [--json] [--threads T] [--device cpu|cuda]

Latency is the median over ``--runs`` forward passes after ``--warmup`` ones (eval mode,
``torch.inference_mode``) of the retrieval module on one 4096-point cloud (target <= 50 ms on
a CPU); the place module (two encoders) is timed the same way. Training throughput is
samples/s of full Adam steps (forward, BCE, backward, step) at ``--train-batch``.
On a shared machine pass ``--threads 1`` for stable numbers: OpenMP threads that lose their
core to another process stall every parallel region.

``--collect`` adds the data-collection rate: ``affordance.collect`` on a small config
(``--collect-piles`` 2-garment piles at 4 cm resolution, 1024-point clouds, 3 retrievals and
1 pick-and-place per pile) with 1 worker (in this process) and with 2 spawned workers, in
the same run; attempts/s counts executed actions over the whole wall time (pile builds and
worker start-up included), and the scaling ratio is the 2-worker rate over the 1-worker one.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import tempfile
import time

import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from affordance.modules import ModuleKind, build_model  # noqa: E402
from scenes.config import OBSERVATION_POINTS  # noqa: E402

TARGET_MS = 50.0


def _cloud(batch: int, n: int, gen: torch.Generator, device: torch.device) -> torch.Tensor:
    # A pile-sized box in the world frame (metres), like a washer drum's contents.
    lo = torch.tensor([-0.3, -0.3, 0.4])
    size = torch.tensor([0.6, 0.6, 0.4])
    return (lo + size * torch.rand(batch, n, 3, generator=gen)).to(device)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _latency_ms(fn, runs: int, warmup: int, device: torch.device
                ) -> tuple[list[float], list[float]]:
    """Wall-clock and process-CPU milliseconds per call. With one thread the CPU time is the
    compute alone, which stays meaningful when other processes take the cores."""
    for _ in range(warmup):
        fn()
    _sync(device)
    wall, cpu = [], []
    for _ in range(runs):
        t, c = time.perf_counter(), time.process_time()
        fn()
        _sync(device)
        wall.append((time.perf_counter() - t) * 1e3)
        cpu.append((time.process_time() - c) * 1e3)
    return wall, cpu


def run(args: argparse.Namespace) -> dict:
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda but torch finds no CUDA device")
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    res: dict = {"device": str(device), "threads": torch.get_num_threads(),
                 "torch": str(torch.__version__), "points": args.points,
                 "target_ms": TARGET_MS}

    retrieval = build_model(ModuleKind.RETRIEVAL).to(device).eval()
    place = build_model(ModuleKind.PLACE).to(device).eval()
    x = _cloud(1, args.points, gen, device)
    pick = torch.tensor([7], device=device)
    with torch.inference_mode():
        lat, lat_cpu = _latency_ms(lambda: retrieval(x), args.runs, args.warmup, device)
        lat_place, _ = _latency_ms(lambda: place(x, pick), max(3, args.runs // 2),
                                   args.warmup, device)
    res.update(inference_ms_median=statistics.median(lat), inference_ms_min=min(lat),
               inference_ms_max=max(lat), inference_cpu_ms_median=statistics.median(lat_cpu),
               place_inference_ms_median=statistics.median(lat_place),
               meets_target=statistics.median(lat) <= TARGET_MS)

    if args.train_steps > 0:
        model = build_model(ModuleKind.RETRIEVAL).to(device).train()
        opt = torch.optim.Adam(model.parameters(), lr=8e-4, weight_decay=1e-4)
        xb = _cloud(args.train_batch, args.points, gen, device)
        idx = torch.randint(args.points, (args.train_batch, 1), generator=gen).to(device)
        lab = torch.randint(2, (args.train_batch,), generator=gen).float().to(device)

        def step() -> None:
            logit = model.logits(xb).gather(1, idx).squeeze(1)
            loss = torch.nn.functional.binary_cross_entropy_with_logits(logit, lab)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        times, _ = _latency_ms(step, args.train_steps, 1, device)
        res.update(train_batch=args.train_batch, train_step_s_median=statistics.median(times)
                   / 1e3, train_samples_per_s=args.train_batch * 1e3 / statistics.median(times))
    return res


def run_collect(args: argparse.Namespace) -> dict:
    """Collection attempts/s with 1 and 2 workers on the same small config."""
    from affordance.collect import CollectConfig, collect

    res: dict = {"collect_scene": args.collect_scene, "collect_piles": args.collect_piles}
    with tempfile.TemporaryDirectory(prefix="collect-bench-") as tmp:
        for w in (1, 2):
            cfg = CollectConfig(scene=args.collect_scene, out=f"{tmp}/w{w}",
                                piles=args.collect_piles, retrievals_per_pile=3,
                                pick_place_per_pile=1, workers=w, garments=2,
                                resolution=0.04, num_points=1024, progress=False)
            st = collect(cfg)
            res[f"collect_attempts_per_s_{w}"] = st.attempts_per_s
            res[f"collect_attempts_{w}"] = st.attempts
            res[f"collect_wall_s_{w}"] = st.wall_time
    r1 = res["collect_attempts_per_s_1"]
    res["collect_scaling"] = res["collect_attempts_per_s_2"] / r1 if r1 else float("nan")
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch default)")
    p.add_argument("--points", type=int, default=OBSERVATION_POINTS,
                   help="cloud size (default %(default)s)")
    p.add_argument("--runs", type=int, default=20, help="timed inference runs")
    p.add_argument("--warmup", type=int, default=3, help="untimed runs first")
    p.add_argument("--train-batch", type=int, default=16)
    p.add_argument("--train-steps", type=int, default=3, help="timed Adam steps (0: skip)")
    p.add_argument("--collect", action="store_true",
                   help="also time data collection with 1 and 2 workers (minutes)")
    p.add_argument("--collect-scene", default="washer", help="scene of --collect")
    p.add_argument("--collect-piles", type=int, default=4,
                   help="piles per --collect run (default %(default)s)")
    args = p.parse_args(argv)
    if args.points < 512 or args.runs < 1:
        p.error("need --points >= 512 (the first SA level's centres) and --runs >= 1")
    if args.collect_piles < 2:
        p.error("need --collect-piles >= 2 (two workers)")
    res = run(args)
    if args.collect:
        res.update(run_collect(args))
    if args.json:
        print(json.dumps(res))
        return 0
    ok = "meets" if res["meets_target"] else "MISSES"
    print(f"affordance inference, {res['points']} points, {res['device']}, "
          f"{res['threads']} threads (torch {res['torch']})")
    print(f"  retrieval: median {res['inference_ms_median']:.1f} ms (min "
          f"{res['inference_ms_min']:.1f}, max {res['inference_ms_max']:.1f}; process CPU "
          f"{res['inference_cpu_ms_median']:.1f} ms); {ok} the {TARGET_MS:.0f} ms target")
    print(f"  place (two encoders): median {res['place_inference_ms_median']:.1f} ms")
    if "train_samples_per_s" in res:
        print(f"  training: {res['train_samples_per_s']:.1f} samples/s at batch "
              f"{res['train_batch']} ({res['train_step_s_median']:.2f} s/step)")
    if "collect_scaling" in res:
        print(f"collection, {res['collect_scene']}, {res['collect_piles']} piles of 2 garments "
              f"(3 retrievals + 1 pick-and-place each):")
        for w in (1, 2):
            rate, n = res[f"collect_attempts_per_s_{w}"], res[f"collect_attempts_{w}"]
            print(f"  {w} worker{'s' if w > 1 else ''}: {rate:.3f} attempts/s ({n} attempts in "
                  f"{res[f'collect_wall_s_{w}']:.1f} s)")
        print(f"  scaling (2-worker rate / 1-worker rate): {res['collect_scaling']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
