"""The NeRF's hash grid on CPU: the C++ kernel against the PyTorch path, at a preset's sizes.

    python -m bench.hashgrid [--preset cpu] [--repeats 20]

Per path: the field's and each proposal network's encoding over one fitting step's samples
(forward alone, and forward with the table's backward), one whole fitting step of a NeRF on
random views, and one image rendered at the NeRF's working size (384 x 216); and the largest
difference between the paths' features, table gradients and logged step losses (0 where
they agree bit for bit). Prints JSON lines and a table. The figures are of the code, not of
a fitted scene: a step and a render cost the same whatever the weights.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from unittest import mock

import numpy as np
import torch

from nacr_core import presets
from nacr_core.nerf import encoding
from nacr_core.nerf.config import NerfConfig
from nacr_core.nerf.fit import TrainingViews
from nacr_core.nerf.fit import fit as fit_nerf
from nacr_core.nerf.model import SceneNerf


def _seconds(f, repeats: int) -> float:
    f()  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        f()
    return (time.perf_counter() - t0) / repeats


def _ring_views(n: int, W: int, H: int, rng) -> TrainingViews:
    K = np.array([[300.0, 0, W / 2], [0, 300.0, H / 2], [0, 0, 1]])
    Rs, cs = [], []
    for i in range(n):
        a = 2 * np.pi * i / n
        c = np.array([np.cos(a), np.sin(a), 0.2])
        z = -c / np.linalg.norm(c)
        x = np.cross([0, 0, 1.0], z)
        x /= np.linalg.norm(x)
        Rs.append(np.stack([x, np.cross(z, x), z], 1))
        cs.append(c)
    ims = [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(n)]
    return TrainingViews(ims, [K] * n, Rs, cs)


def measure(cfg: NerfConfig, repeats: int) -> list[dict]:
    rng = np.random.default_rng(0)
    rays = cfg.rays_per_batch + cfg.depth_rays
    model = SceneNerf(cfg, 1)
    encs = [("field", model.enc, cfg.nerf_samples)] + [
        (f"proposal {i}", p.enc, s)
        for i, (p, s) in enumerate(zip(model.proposals, cfg.proposal_samples))
    ]
    views = _ring_views(12, 384, 216, rng)
    sparse = (rng.integers(0, 12, 2000), rng.uniform([0, 0], [384, 216], (2000, 2)))
    sparse = (*sparse, rng.uniform(0.8, 1.2, 2000))
    step_cfg = dataclasses.replace(cfg, steps=repeats, log_every=10**9)
    built = encoding._kernel() is not None
    rows, outputs = [], {}
    for path in ("cpp", "torch") if built else ("torch",):
        kernel = encoding._kernel() if path == "cpp" else None
        with mock.patch.object(encoding, "_kernel", lambda k=kernel: k):
            row = {"bench": "hashgrid", "path": path}
            for name, enc, samples in encs:
                x = torch.rand(rays * samples, 3, generator=torch.Generator().manual_seed(0))
                g = torch.randn(len(x), enc.out_dim, generator=torch.Generator().manual_seed(1))

                def train(enc=enc, x=x, g=g):
                    enc.table.grad = None
                    (enc(x) * g).sum().backward()

                with torch.no_grad():
                    row[f"{name} forward ms"] = 1000 * _seconds(lambda e=enc, x=x: e(x), repeats)
                row[f"{name} forward+backward ms"] = 1000 * _seconds(train, repeats)
                train()
                outputs.setdefault(name, []).append((enc(x).detach(), enc.table.grad.clone()))
            fit_nerf(views, dataclasses.replace(step_cfg, steps=2), sparse_depth=sparse)  # warm-up
            _, log_rows = fit_nerf(views, step_cfg, sparse_depth=sparse)
            row["fit step s"] = log_rows[-1]["seconds"] / repeats  # the loop's, not the set-up's
            outputs.setdefault("fit loss", []).append(
                [r["value"] for r in log_rows if r["metric"] == "loss"]
            )
            cam = (views.K[0], views.R_world_from_cam[0], views.centres[0], 384, 216)
            row["render 384x216 s"] = _seconds(lambda cam=cam: model.render_image(*cam), 1)
        rows.append(row)
    if built:  # the largest difference between the paths' features, table gradients, losses
        cpp, torch_path = zip(*outputs.values())
        rows[0]["max difference"] = max(
            float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
            for pair in zip(cpp, torch_path)
            for a, b in zip(*pair)
        )
    return rows


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args(argv)
    cfg = presets.resolve(args.preset, "nerf", NerfConfig)
    rows = measure(cfg, args.repeats)
    for r in rows:
        print(json.dumps(r))
    keys = [k for k in rows[0] if k not in ("bench", "path")]
    print("| path | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for r in rows:
        vals = [f"{r[k]:.3g}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys]
        print(f"| {r['path']} | " + " | ".join(vals) + " |")
    if len(rows) == 1:
        print("the C++ kernel did not build here (see the warning above): PyTorch's path only")
    return rows


if __name__ == "__main__":
    main()
