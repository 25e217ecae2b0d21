"""The GPU section: the CPU benchmarks' lines with device=cuda where one exists, and what a GPU
would give projected from the FLOPs where none does; prints one JSON line.

* ``measured`` (only with CUDA): ``benchmarks/detect.py --device cuda`` (the CPN, CPN x
  antipodal and VGN at the 4 mm and 3 mm volumes: the networks on the GPU, the contacts, ray
  march and approach screen on the CPU as in the eval), the fusion of one 640x480 depth frame
  into a TSDF volume on ``cuda`` against the same on the CPU, and CPN training steps (the default
  preset, 2 volumes of 512 pairs) on ``cuda`` against the CPU, each with its ratio.
* ``projection`` (always): per volume, the CPN U-Net's forward FLOPs (``training.cpn.conv_macs``),
  its CPU time measured here (the detector's inference path), the FLOP rate that makes, and the
  time the same FLOPs take at ``--gpu-tflops`` sustained (default 15 TFLOP/s: a conservative
  share of a data-centre GPU's float32 peak for 3-D convolutions of these small widths; an
  assumption, stated in the line); the CPN detection's projected total keeps the CPU steps'
  measured time (contacts, ray march, approach: ``benchmarks/detect.py``'s split).

    .venv/bin/python benchmarks/gpu.py [--gpu-tflops 15] [--repeats 3]
    .venv/bin/python benchmarks/gpu.py --smoke     # the 6 mm volume only, 1 repeat: not a measurement
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

VOLUMES = {"default": (64, 64, 48), "fine": (96, 96, 72), "paper": (128, 128, 96)}


def _median_s(f, repeats: int, sync=lambda: None) -> float:
    f()  # warm-up
    sync()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        sync()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def projection(volumes: list[str], repeats: int, gpu_tflops: float) -> dict:
    """The CPN U-Net's FLOPs per volume, its measured CPU time, the projected GPU time."""
    import torch

    from training.cpn import CPNParams, build_cpn, conv_macs
    from training.methods import default_checkpoint

    path = default_checkpoint()
    if path is not None:
        from training.checkpoint import load_checkpoint

        state = load_checkpoint(path, map_location="cpu")
        params = CPNParams.from_dict(state["model_params"])
    else:
        params = CPNParams()
    torch.manual_seed(0)
    model = build_cpn(params).eval().to(memory_format=torch.channels_last_3d)  # the detector's layout
    out = {}
    for name in volumes:
        shape = VOLUMES[name]
        x = torch.rand(1, 1, *shape) * 2 - 1
        with torch.inference_mode():
            cpu_s = _median_s(lambda x=x: model.features(x), repeats)
        flop = 2.0 * conv_macs(params, shape)
        out[name] = {
            "shape": list(shape),
            "unet_gflop": round(flop / 1e9, 3),
            "cpu_unet_ms": round(cpu_s * 1e3, 2),
            "cpu_gflops_per_s": round(flop / cpu_s / 1e9, 2),
            "projected_gpu_unet_ms": round(flop / (gpu_tflops * 1e12) * 1e3, 3),
        }
    return out


def measured(repeats: int, smoke: bool) -> dict:
    """The same lines on CUDA: detection, fusion and training steps, each against the CPU."""
    import torch

    from datagen.tsdf import TSDFVolume
    from training.cpn import CPNParams, build_cpn

    sync = torch.cuda.synchronize
    res: dict = {"device_name": torch.cuda.get_device_name(0)}
    vols = "default" if smoke else "fine,paper"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "detect.py"),
            "--device",
            "cuda",
            "--volumes",
            vols,
            "--methods",
            "cpn,cpn_antipodal,vgn",
            "--repeats",
            str(repeats),
        ],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    res["detect"] = json.loads(proc.stdout.strip().splitlines()[-1]) if proc.returncode == 0 else {"error": proc.stderr[-500:]}
    # fusion of one 640x480 frame, CUDA against CPU
    h, w = (120, 160) if smoke else (480, 640)
    K = np.array([[w * 0.98, 0, w / 2], [0, w * 0.98, h / 2], [0, 0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[2, 3] = 0.6
    depth = np.full((h, w), 0.55, np.float32)
    fusion = {}
    for dev in ("cpu", "cuda"):
        vol = TSDFVolume(np.array([-0.192, -0.192, -0.01]), 0.004, VOLUMES["fine"], 0.012, device=dev)
        fusion[dev] = _median_s(lambda vol=vol: vol.integrate(depth, K, T), repeats, sync if dev == "cuda" else lambda: None)
    res["fusion_640x480_ms"] = {k: round(v * 1e3, 3) for k, v in fusion.items()}
    res["fusion_cpu_over_cuda"] = round(fusion["cpu"] / fusion["cuda"], 2)
    # training steps of the CPN (default preset, 2 volumes x 512 pairs, 48^3 crops)
    steps = {}
    for dev in ("cpu", "cuda"):
        torch.manual_seed(0)
        model = build_cpn(CPNParams()).to(dev)
        opt = torch.optim.Adam(model.parameters(), 1e-3)
        x = (torch.rand(2, 1, 48, 48, 48) * 2 - 1).to(dev)
        w1, w2 = (torch.rand(2, 512, 3) * 48).to(dev), (torch.rand(2, 512, 3) * 48).to(dev)

        def step(model=model, opt=opt, x=x, w1=w1, w2=w2):
            loss = model(x, w1, w2).float().mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        steps[dev] = _median_s(step, repeats, sync if dev == "cuda" else lambda: None)
    res["train_step_ms"] = {k: round(v * 1e3, 2) for k, v in steps.items()}
    res["train_cpu_over_cuda"] = round(steps["cpu"] / steps["cuda"], 2)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gpu-tflops", type=float, default=15.0, help="sustained float32 TFLOP/s assumed for the projection")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--smoke", action="store_true", help="the 6 mm volume only, 1 repeat (not a measurement)")
    args = ap.parse_args(argv)
    if args.gpu_tflops <= 0:
        print(f"error: --gpu-tflops must be > 0, got {args.gpu_tflops}", file=sys.stderr)
        return 1
    if args.smoke:
        args.repeats = 1
    import torch

    cuda = bool(torch.cuda.is_available())
    volumes = ["default"] if args.smoke else ["default", "fine", "paper"]
    out = {
        "benchmark": "gpu",
        "smoke": args.smoke,
        "cuda": cuda,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cpus": os.cpu_count(),
        "loadavg_1m": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
        "assumed_gpu_tflops": args.gpu_tflops,
        "projection": projection(volumes, args.repeats, args.gpu_tflops),
        "measured": measured(args.repeats, args.smoke) if cuda else None,
    }
    if not cuda:
        out["measured_skipped"] = "torch sees no CUDA device: the projection only"
    print(json.dumps(out, separators=(",", ":")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
