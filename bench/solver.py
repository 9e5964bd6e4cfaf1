"""Ray-solver latency: 972 rays (36 x 27 patch grid), 256 hypotheses, 40% outliers.

python -m bench.solver [--repeats 50]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from nacr_core import geometry as geo


def main(repeats: int = 50) -> dict:
    rng = np.random.default_rng(0)
    R = geo.rotation_from_quat(rng.normal(size=4))
    c = rng.uniform(-2, 2, 3)
    K = geo.intrinsics_matrix(300, 300, 252, 189)
    uv = geo.patch_centres(504, 378, 14)
    d, m = geo.plucker_rays(uv, K, R, c)
    cam = geo.cam_directions(uv, K)
    bad = rng.random(len(d)) < 0.4
    d[bad] = rng.normal(size=(bad.sum(), 3))
    d[bad] /= np.linalg.norm(d[bad], axis=1, keepdims=True)
    m[bad] = np.cross(rng.uniform(-5, 5, (bad.sum(), 3)), d[bad])
    w = rng.uniform(0.5, 2, len(d))
    cfg = geo.RansacConfig(hypotheses=256)
    times, errs = [], []
    for i in range(repeats):
        t0 = time.perf_counter()
        sol = geo.solve_pose(cam, d, m, w, w, 2.0, cfg, np.random.default_rng(i))
        times.append(time.perf_counter() - t0)
        errs.append(geo.rotation_error_deg(sol.R_world_from_cam_33, R))
    out = {
        "bench": "solver",
        "rays": len(d),
        "hypotheses": 256,
        "median_ms": 1000 * float(np.median(times)),
        "p90_ms": 1000 * float(np.quantile(times, 0.9)),
        "max_rot_err_deg": float(max(errs)),
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=50)
    main(ap.parse_args().repeats)
