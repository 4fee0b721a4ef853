#!/usr/bin/env python3
"""Mitsuba 3 reference rows for `cargo bench --bench diffrender` (docs: shared design §D.2/D.3).

Given a scene description written by the bench (JSON):

    {"mesh": "base.ply", "perturbed": "perturbed.ply",
     "cameras": [{"position": [x, y, z], "target": [0, 0, 0], "up": [0, 0, 1], "fov": 40, "res": 512}, ...]}

it times one optimisation iteration of the perturbed mesh against targets rendered from the base
mesh, with Mitsuba 3 `llvm_ad_rgb` on `--threads` threads:

* `--path aov`: the `aov` integrator (`dd.y:depth, nn:sh_normal`), L2 loss over the 4 channels
  of every view, `dr.backward` to `vertex_positions` (interior gradients only: AOVs have no
  discontinuity term), then a gradient step and `params.update()` (BVH rebuild).
* `--path direct_projective`: constant environment, diffuse BSDF, `direct_projective`
  (projective sampling: silhouette gradients), `sppc = sppp = 1, sppi = 0` as §D.2, L2 loss on
  RGB. Dr.Jit with Debian 12's libLLVM-15 aborts on this path (`Cannot select: fmaximum`), so a
  libLLVM 19 is used: `$DRJIT_LIBLLVM_PATH` if set, else the cache folder
  (`$DIMER_LLVM_CACHE`, default ~/.cache/dimer/llvm19) filled with `apt-get download libllvm19`
  + `dpkg -x` (nothing is installed). Without one, the path is skipped with a reason.

Timing: forward (render of all views + loss, evaluated), backward (`dr.backward`, the step and
`params.update()`), total; median over `--iters` iterations after `--warmup` warm-ups; the first
iteration (JIT compilation) separately; peak RSS of this process.

`--grad-out FILE` (aov only) additionally writes the position gradients [2, V, 3] f32 (raw little
endian) of DiMeR's normal term Σ_views mean(M_gt ⊗ (1 − N·N_gt)), then of its depth term
Σ_views mean(M_gt ⊗ |D − D_gt|), M_gt = (D_gt > 0), on the perturbed mesh at `--grad-spp`
samples per pixel (target and render with the same sampler seed), for the bench's cosine column.

Prints one JSON object on the last line of stdout. Exit code 0 with {"skipped": reason} when
Mitsuba is missing or the path cannot run here.
"""

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import time


def find_llvm(fetch: bool):
    """A libLLVM ≥ 16 for Dr.Jit: (path, None) or (None, reason)."""
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return os.environ["DRJIT_LIBLLVM_PATH"], None
    cache = os.environ.get("DIMER_LLVM_CACHE", os.path.expanduser("~/.cache/dimer/llvm19"))
    lib = os.path.join(cache, "usr/lib/x86_64-linux-gnu/libLLVM.so.19.1")
    if os.path.exists(lib):
        return lib, None
    if not fetch:
        return None, f"no libLLVM 19 in {cache} (run with --fetch-llvm)"
    if not shutil.which("apt-get") or not shutil.which("dpkg"):
        return None, "no apt-get/dpkg to fetch libllvm19"
    os.makedirs(cache, exist_ok=True)
    dl = os.path.join(cache, "deb")
    os.makedirs(dl, exist_ok=True)
    r = subprocess.run(["apt-get", "download", "libllvm19"], cwd=dl, capture_output=True, text=True)
    debs = [f for f in os.listdir(dl) if f.endswith(".deb")]
    if r.returncode != 0 or not debs:
        return None, "apt-get download libllvm19 failed: " + (r.stderr.strip().splitlines() or ["?"])[-1]
    r = subprocess.run(["dpkg", "-x", os.path.join(dl, debs[0]), cache], capture_output=True, text=True)
    if r.returncode != 0 or not os.path.exists(lib):
        return None, "dpkg -x of libllvm19 failed: " + r.stderr.strip()
    return lib, None


def peak_rss_mib():
    """VmHWM of this process (ru_maxrss would carry the parent's peak over the exec)."""
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--path", choices=["aov", "direct_projective"], default="aov")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--fetch-llvm", action="store_true")
    ap.add_argument("--grad-out")
    ap.add_argument("--grad-spp", type=int, default=4)
    a = ap.parse_args()

    def done(obj):
        obj.setdefault("path", a.path)
        print(json.dumps(obj), flush=True)
        sys.exit(0)

    llvm, why = find_llvm(a.fetch_llvm)
    if llvm:
        os.environ["DRJIT_LIBLLVM_PATH"] = llvm
    elif a.path == "direct_projective":
        done({"skipped": f"direct_projective needs libLLVM ≥ 16 (Debian 12's 15 aborts: fmaximum): {why}"})
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError as e:
        done({"skipped": f"mitsuba not installed ({e}); pip install mitsuba==3.9.1 drjit==1.5.0"})
    mi.set_variant("llvm_ad_rgb")
    mi.set_log_level(mi.LogLevel.Error)  # stdout carries the JSON
    dr.set_thread_count(a.threads)

    desc = json.load(open(a.scene))
    base_dir = os.path.dirname(os.path.abspath(a.scene))
    mesh_path = lambda k: os.path.join(base_dir, desc[k])

    def sensor(c):
        return {
            "type": "perspective",
            "fov": c["fov"],
            "fov_axis": "x",
            "near_clip": 0.1,
            "far_clip": 1000.0,
            "to_world": mi.ScalarTransform4f().look_at(origin=c["position"], target=c["target"], up=c["up"]),
            "film": {"type": "hdrfilm", "width": c["res"], "height": c["res"], "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": 1},
        }

    scene_dict = {"type": "scene"}
    if a.path == "aov":
        scene_dict["integrator"] = {"type": "aov", "aovs": "dd.y:depth,nn:sh_normal"}
    else:
        scene_dict["integrator"] = {"type": "direct_projective", "sppc": 1, "sppp": 1, "sppi": 0}
        scene_dict["light"] = {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}}
    for i, c in enumerate(desc["cameras"]):
        scene_dict[f"cam{i}"] = sensor(c)
    shape = {"type": "ply", "filename": mesh_path("mesh"), "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.7}}}
    scene_dict["mesh"] = shape
    scene = mi.load_dict(scene_dict)
    perturbed = mi.traverse(mi.load_dict({"type": "ply", "filename": mesh_path("perturbed")}))["vertex_positions"]
    params = mi.traverse(scene)
    key = "mesh.vertex_positions"
    sensors = scene.sensors()
    nviews = len(sensors)

    # Targets from the base mesh, then the perturbed mesh is the parameter.
    targets = [mi.render(scene, sensor=s, spp=1, seed=1000 + i) for i, s in enumerate(sensors)]
    dr.eval(targets)
    params[key] = mi.Float(perturbed)
    params.update()

    def scalar(x):
        return float(dr.ravel(x)[0])

    def iteration(it):
        t0 = time.perf_counter()
        dr.enable_grad(params[key])
        params.update()
        loss = mi.Float(0.0)
        for i, s in enumerate(sensors):
            img = mi.render(scene, params, sensor=s, spp=1, seed=it * nviews + i)
            if a.path == "direct_projective":
                img = img[:, :, :3]
                tgt = targets[i][:, :, :3]
            else:
                tgt = targets[i]
            loss += dr.mean(dr.square(img - tgt), axis=None)
        dr.eval(loss)
        t1 = time.perf_counter()
        dr.backward(loss)
        g = dr.grad(params[key])
        p = dr.detach(params[key]) - a.lr * g
        gnorm = dr.norm(g)
        params[key] = p
        params.update()
        dr.eval(params[key], gnorm)
        t2 = time.perf_counter()
        return t1 - t0, t2 - t1, t2 - t0, scalar(gnorm), scalar(loss)

    first = iteration(0)
    runs = [iteration(k) for k in range(1, a.warmup + a.iters)][a.warmup - 1:]
    med = lambda j: statistics.median(r[j] for r in runs)
    out = {
        "path": a.path,
        "mitsuba": mi.__version__,
        "drjit": dr.__version__,
        "variant": mi.variant(),
        "threads": a.threads,
        "libllvm": os.environ.get("DRJIT_LIBLLVM_PATH", "system default"),
        "views": nviews,
        "res": desc["cameras"][0]["res"],
        "vertices": dr.width(params[key]) // 3,
        "forward_s": med(0),
        "backward_s": med(1),
        "total_s": med(2),
        "runs_total_s": [r[2] for r in runs],
        "first_iteration_s": first[2],
        "grad_norm": runs[-1][3],
        "loss": runs[-1][4],
        "peak_rss_mib": peak_rss_mib(),
    }

    if a.grad_out and a.path == "aov":
        # DiMeR's depth + normal terms on the perturbed mesh (no step), at grad_spp; targets
        # (and M_gt) from the base mesh at the same spp.
        base = mi.traverse(mi.load_dict({"type": "ply", "filename": mesh_path("mesh")}))["vertex_positions"]
        params[key] = mi.Float(base)
        params.update()
        tg = [mi.render(scene, sensor=s, spp=a.grad_spp, seed=5000 + i) for i, s in enumerate(sensors)]
        dr.eval(tg)
        import array

        grads = array.array("f")
        losses = []
        for term in ("normal", "depth"):
            params[key] = mi.Float(perturbed)
            dr.enable_grad(params[key])
            params.update()
            loss = mi.Float(0.0)
            for i, s in enumerate(sensors):
                # The same seed as the target's: the same sub-pixel sample positions.
                img = mi.render(scene, params, sensor=s, spp=a.grad_spp, seed=5000 + i)
                t = tg[i]
                m = dr.select(t[:, :, 0] > 0, 1.0, 0.0)
                if term == "normal":
                    dot = img[:, :, 1] * t[:, :, 1] + img[:, :, 2] * t[:, :, 2] + img[:, :, 3] * t[:, :, 3]
                    loss += dr.mean(m * (1.0 - dot), axis=None)
                else:
                    loss += dr.mean(m * dr.abs(img[:, :, 0] - t[:, :, 0]), axis=None)
            dr.backward(loss)
            g = dr.grad(params[key])
            dr.eval(g)
            grads.extend(array.array("f", g))
            losses.append(scalar(loss))
        with open(a.grad_out, "wb") as f:
            grads.tofile(f)
        out["grad_out"] = a.grad_out
        out["grad_spp"] = a.grad_spp
        out["grad_loss_normal_depth"] = losses
    done(out)


if __name__ == "__main__":
    main()
