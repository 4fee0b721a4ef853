#!/usr/bin/env python3
"""Independent reference implementations of dimer's eval metrics (numpy / scipy / scikit-image).

Used by tests/eval.rs and benches/eval.rs; inputs are raw little-endian float32 files so both
sides see exactly the same values. Prints one JSON object.

  points  --pred P.f32 --gt G.f32 [--tau 0.1] [--time N]   (N x 3 points each)
      Chamfer (non-squared mean of both directions / 2, and kaolin/pytorch3d squared sum) and
      F1@tau with standard precision/recall, nearest neighbours by scipy.spatial.cKDTree.
  images  --a A.f32 --b B.f32 --w W --h H --c C            (H x W x C in [0,1])
      PSNR (data range 1) and skimage.metrics.structural_similarity(gaussian_weights=True,
      sigma=1.5, use_sample_covariance=False, data_range=1, channel_axis=2).
  normals --w W --h H --pred a.f32,b.f32 --gt ... [--mask ...]   (H x W x 3 encoded (n+1)/2; mask H x W)
      DSINE pixel-pooled and Marigold per-image-averaged angular-error statistics.
"""
import argparse, json, sys, time
import numpy as np


def load_pts(path):
    return np.fromfile(path, dtype="<f4").reshape(-1, 3).astype(np.float64)


def geometry(pred, gt, tau):
    from scipy.spatial import cKDTree
    d_pg, _ = cKDTree(gt).query(pred, k=1)
    d_gp, _ = cKDTree(pred).query(gt, k=1)
    precision = float(np.mean(d_pg < tau))
    recall = float(np.mean(d_gp < tau))
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {
        "cd_l2_mean": float((d_pg.mean() + d_gp.mean()) / 2),
        "cd_sq_sum": float((d_pg ** 2).mean() + (d_gp ** 2).mean()),
        "pred_to_gt": float(d_pg.mean()),
        "gt_to_pred": float(d_gp.mean()),
        "precision": precision,
        "recall": recall,
        "f1": f1,
    }


def cmd_points(a):
    pred, gt = load_pts(a.pred), load_pts(a.gt)
    out = geometry(pred, gt, a.tau)
    if a.time:
        ts = []
        for _ in range(a.time):
            t = time.perf_counter()
            geometry(pred, gt, a.tau)
            ts.append(time.perf_counter() - t)
        out["median_seconds"] = float(np.median(ts))
    print(json.dumps(out))


def cmd_images(a):
    from skimage.metrics import structural_similarity
    x = np.fromfile(a.a, dtype="<f4").reshape(a.h, a.w, a.c).astype(np.float64)
    y = np.fromfile(a.b, dtype="<f4").reshape(a.h, a.w, a.c).astype(np.float64)
    mse = np.mean((x - y) ** 2)
    psnr = float("inf") if mse == 0 else float(10 * np.log10(1.0 / mse))
    s = structural_similarity(x, y, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                              data_range=1.0, channel_axis=2)
    print(json.dumps({"psnr": psnr if np.isfinite(psnr) else "inf", "ssim": float(s)}))


def stats(err):
    err = np.asarray(err, dtype=np.float64)
    return {
        "mean": float(err.mean()),
        "median": float(np.median(err)),
        "rmse": float(np.sqrt((err ** 2).mean())),
        "within_11_25": float(100 * np.mean(err < 11.25)),
        "within_22_5": float(100 * np.mean(err < 22.5)),
        "within_30": float(100 * np.mean(err < 30)),
        "pixels": int(err.size),
    }


def cmd_normals(a):
    preds, gts = a.pred.split(","), a.gt.split(",")
    masks = a.mask.split(",") if a.mask else [None] * len(gts)
    all_err, per = [], []
    for p, g, m in zip(preds, gts, masks):
        P = np.fromfile(p, dtype="<f4").reshape(a.h, a.w, 3).astype(np.float64) * 2 - 1
        G = np.fromfile(g, dtype="<f4").reshape(a.h, a.w, 3).astype(np.float64) * 2 - 1
        gl = np.linalg.norm(G, axis=2)
        if m is not None:
            M = np.fromfile(m, dtype="<f4").reshape(a.h, a.w) > 0.5
        else:
            M = (gl >= 0.5) & (gl <= 1.5)
        M &= gl > 0
        pl = np.linalg.norm(P, axis=2)
        cos = np.sum(P * G, axis=2) / np.maximum(pl * gl, 1e-300)
        e = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        e[pl == 0] = 90.0
        e = e[M]
        all_err.append(e)
        if e.size:
            per.append(stats(e))
    pooled = stats(np.concatenate(all_err))
    keys = ["mean", "median", "rmse", "within_11_25", "within_22_5", "within_30"]
    per_image = {k: float(np.mean([s[k] for s in per])) for k in keys}
    print(json.dumps({"pooled": pooled, "per_image": per_image}))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("points"); p.add_argument("--pred", required=True); p.add_argument("--gt", required=True)
    p.add_argument("--tau", type=float, default=0.1); p.add_argument("--time", type=int, default=0)
    p = sub.add_parser("images"); p.add_argument("--a", required=True); p.add_argument("--b", required=True)
    for k in ("w", "h", "c"):
        p.add_argument("--" + k, type=int, required=True)
    p = sub.add_parser("normals"); p.add_argument("--pred", required=True); p.add_argument("--gt", required=True)
    p.add_argument("--mask"); p.add_argument("--w", type=int, required=True); p.add_argument("--h", type=int, required=True)
    a = ap.parse_args()
    {"points": cmd_points, "images": cmd_images, "normals": cmd_normals}[a.cmd](a)


if __name__ == "__main__":
    sys.exit(main())
