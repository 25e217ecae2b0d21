"""Training and inference throughput of the CPN on this machine; prints one JSON line.

Synthetic shards of the chosen volume (default 64 x 64 x 48 at 6 mm, fine 96 x 96 x 72 at 4 mm) feed the real DataLoader and the
default train config (preset cpu, 512 pairs per volume, 2 volumes per step, 2 workers). Reported:
training volumes/s and pairs/s, the data loader's share of the step time (time spent waiting
for a batch / step time), inference pairs/s on one volume (U-Net once + the pair head), and the
3-D convolutions' achieved GFLOP/s against a float32 matmul's GFLOP/s measured in the same run
(the ceiling of this CPU for dense arithmetic).

    .venv/bin/python benchmarks/train.py [--steps 6] [--preset cpu|paper] [--volume default|fine|paper]
        [--crop X Y Z]
    .venv/bin/python benchmarks/train.py --smoke      # 1 step, 16^3 crops too, no loader workers: not a measurement

``--crop``: the same steps also on (X, Y, Z) crops of the volumes (``train.crop_voxels``), timed in
the same run; ``crop_speedup`` is the whole-volume step time over the crop step time.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def matmul_gflops(seconds: float = 1.0) -> float:
    import torch

    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    a @ b
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ b
        n += 1
    return 2 * 1024**3 * n / (time.perf_counter() - t0) / 1e9


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=6, help="timed optimisation steps")
    ap.add_argument("--preset", default="cpu", choices=["cpu", "paper"])
    ap.add_argument("--volume", default="default", choices=["default", "fine", "paper"])
    ap.add_argument("--workers", type=int, default=None, help="DataLoader workers (default: train.num_workers)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: the stage's default, half the cores)")
    ap.add_argument("--crop", type=int, nargs=3, default=None, help="also time training on crops of this size")
    ap.add_argument("--smoke", action="store_true", help="a tiny run through every code path (not a measurement)")
    args = ap.parse_args(argv)
    if args.smoke:
        args.steps, args.volume, args.crop = 1, "default", args.crop or [16, 16, 16]
        args.workers = 0 if args.workers is None else args.workers

    import numpy as np
    import torch

    from datagen.config import TrainConfig
    from tests.train_fixtures import make_shards
    from training.dataset import VolumePairDataset, find_shards, index_shards, make_loader
    from training.cpn import build_cpn, conv_macs, count_parameters
    from training.metrics import bce_loss
    from training.cpnkind import model_params

    shape, voxel, trunc = {
        "default": ((64, 64, 48), 0.006, 0.018),
        "fine": ((96, 96, 72), 0.004, 0.012),
        "paper": ((128, 128, 96), 0.003, 0.005),
    }[args.volume]
    from datagen.runtime import cpu_threads

    torch.set_num_threads(cpu_threads(args.threads))
    t = TrainConfig(preset=args.preset)
    workers = t.num_workers if args.workers is None else args.workers
    with tempfile.TemporaryDirectory() as tmp:
        folder = make_shards(
            Path(tmp) / "scenes",
            shards=1,
            scenes_per_shard=2,
            seed=0,
            shape=shape,
            voxel_size_m=voxel,
            truncation_m=trunc,
            pairs_per_object=200,
            volumes=4,
        )
        index = index_shards(find_shards(folder))
        torch.manual_seed(0)
        params = model_params(t, voxel)
        model = build_cpn(params, "cpu")
        opt = torch.optim.Adam(model.parameters(), lr=t.lr)

        def timed_steps(crop):
            ds = VolumePairDataset(index, index.volumes, t.pairs_per_volume, t.positive_fraction, True, seed=0, crop=crop)
            loader = make_loader(ds, t.batch_volumes, True, workers, seed=0)

            def batches():
                epoch = 0
                while True:
                    loader.sampler.set_epoch(epoch)
                    yield from loader
                    epoch += 1

            it = batches()
            step_times, waits = [], []
            for step in range(args.steps + 1):  # step 0 warms up (oneDNN kernels, worker start)
                t0 = time.perf_counter()
                b = next(it)
                t1 = time.perf_counter()
                loss = bce_loss(model(b["tsdf"], b["w1"], b["w2"]), b["label"])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                t2 = time.perf_counter()
                if step:
                    step_times.append(t2 - t0)
                    waits.append(t1 - t0)
            it.close()  # the loader and its workers end with this function
            return float(np.mean(step_times)), float(np.sum(waits) / np.sum(step_times))

        step_s, wait_share = timed_steps(None)
        vol_s = t.batch_volumes / step_s
        crop_step_s = timed_steps(tuple(args.crop))[0] if args.crop else None

        # inference: one volume, the U-Net once and many pairs through the head
        model.eval()
        rng = np.random.default_rng(0)
        n_pairs = 2000 if args.smoke else 20000
        extent = np.array(shape) * voxel
        p1 = rng.uniform(0, extent, (n_pairs, 3))
        p2 = p1 + rng.normal(0, 0.02, (n_pairs, 3))
        tsdf = rng.uniform(-1, 1, shape).astype(np.float32)
        model.pair_scorer(tsdf, np.zeros(3), voxel)(p1[:10], p2[:10])  # warm-up
        t0 = time.perf_counter()
        score = model.pair_scorer(tsdf, np.zeros(3), voxel)
        t1 = time.perf_counter()
        score(p1, p2)
        t2 = time.perf_counter()

    macs = conv_macs(params, shape)
    conv_gflops = 3 * 2 * macs * vol_s / 1e9  # backward ~ 2x forward
    peak = matmul_gflops(0.1 if args.smoke else 1.0)
    result = {
        "benchmark": "train",
        "smoke": args.smoke,
        "device": "cpu",
        "torch_threads": torch.get_num_threads(),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "preset": args.preset,
        "channels": params.channels,
        "parameters": count_parameters(model),
        "volume_shape": list(shape),
        "pairs_per_volume": t.pairs_per_volume,
        "batch_volumes": t.batch_volumes,
        "num_workers": workers,
        "train_step_s": round(step_s, 4),
        "train_volumes_per_s": round(vol_s, 3),
        "train_pairs_per_s": round(vol_s * t.pairs_per_volume, 1),
        "loader_share_of_step": round(wait_share, 4),
        "minutes_per_1000_volume_samples": round(1000 / vol_s / 60, 2),
        "infer_unet_s": round(t1 - t0, 4),
        "infer_pairs_per_s": round(n_pairs / (t2 - t0), 1),
        "infer_head_pairs_per_s": round(n_pairs / (t2 - t1), 1),
        "conv_gmac_per_volume": round(macs / 1e9, 3),
        "train_conv_gflops_per_s": round(conv_gflops, 2),
        "matmul_gflops_per_s": round(peak, 2),
        "conv_to_matmul_ratio": round(conv_gflops / peak, 4),
    }
    if crop_step_s is not None:
        result.update(
            crop_voxels=list(args.crop),
            crop_train_step_s=round(crop_step_s, 4),
            crop_train_volumes_per_s=round(t.batch_volumes / crop_step_s, 3),
            crop_speedup=round(step_s / crop_step_s, 3),
        )
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
