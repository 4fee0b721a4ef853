#!/usr/bin/env python3
"""Self-checks of tools/reference_dimer.py and tools/convert_checkpoint.py against independent
formulations (brute-force loops, analytic properties). Run by tests/model.rs; exits 0 on
success, 1 on a failure, 77 when numpy or safetensors is missing (the Rust test then skips)."""
import json
import math
import os
import subprocess
import sys
import tempfile

try:
    import numpy as np
    import safetensors.numpy  # noqa: F401
except ImportError as e:
    print(f"SKIP: {e} (run tools/setup.sh)")
    sys.exit(77)

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import convert_checkpoint as cc  # noqa: E402
import reference_dimer as ref  # noqa: E402

FAILED = []


def check(cond, what):
    if not cond:
        FAILED.append(what)
        print(f"FAIL: {what}")
    else:
        print(f"ok: {what}")


def close(a, b, tol=1e-12):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return a.shape == b.shape and np.max(np.abs(a - b), initial=0) <= tol * max(1.0, np.max(np.abs(b), initial=0))


rng = np.random.default_rng(1234)

# --- grid_sample against the tent-function formula summed over every pixel --------------
def grid_sample_brute(plane, gx, gy):
    c, h, w = plane.shape
    out = np.zeros((len(gx), c))
    for m in range(len(gx)):
        # align_corners=False: pixel j's centre sits at normalised x = (2j + 1)/W - 1
        px = ((gx[m] + 1) * w - 1) / 2
        py = ((gy[m] + 1) * h - 1) / 2
        for i in range(h):
            for j in range(w):
                wgt = max(0.0, 1 - abs(px - j)) * max(0.0, 1 - abs(py - i))
                out[m] += wgt * plane[:, i, j]
    return out


plane = rng.normal(size=(3, 5, 7))
gx = np.concatenate([rng.uniform(-1.3, 1.3, 200), [-1, 1, 0, -1 + 1 / 7]])
gy = np.concatenate([rng.uniform(-1.3, 1.3, 200), [-1, 1, 0, -1 + 1 / 5]])
check(close(ref.grid_sample(plane, gx, gy), grid_sample_brute(plane, gx, gy)), "grid_sample = brute-force bilinear (non-square, outside points)")
# pixel centre (0, 0) of a plane is at g = (1/W - 1, 1/H - 1); the corner g = (-1, -1) sees a quarter of it
s = ref.grid_sample(plane, np.array([1 / 7 - 1, -1.0]), np.array([1 / 5 - 1, -1.0]))
check(close(s[0], plane[:, 0, 0]) and close(s[1], plane[:, 0, 0] / 4), "grid_sample: pixel centre exact, corner zero-padded")

# --- bicubic: brute-force Keys kernel, constant and linear reproduction -------------------
def keys(s, a=-0.75):
    s = abs(s)
    if s <= 1:
        return (a + 2) * s ** 3 - (a + 3) * s ** 2 + 1
    if s < 2:
        return a * s ** 3 - 5 * a * s ** 2 + 8 * a * s - 4 * a
    return 0.0


def resize_brute(img, g, p):
    scale = g / (p + 0.1)
    out = np.zeros((p, p, img.shape[-1]))
    for y in range(p):
        for x in range(p):
            sy, sx = (y + 0.5) * scale - 0.5, (x + 0.5) * scale - 0.5
            for i in range(-4, g + 4):
                for j in range(-4, g + 4):
                    out[y, x] += keys(sy - i) * keys(sx - j) * img[min(max(i, 0), g - 1), min(max(j, 0), g - 1)]
    return out.reshape(p * p, -1)


for g, p in ((3, 4), (14, 32), (14, 8), (5, 5)):
    pos = rng.normal(size=(g * g, 4))
    got = ref.resize_pos_embed(pos, g, p)
    want = pos if g == p else resize_brute(pos.reshape(g, g, 4), g, p)
    check(close(got, want), f"pos-embed resize {g}->{p} = brute-force Keys kernel (A=-0.75, +0.1 scale, clamped)")
const = np.full((14 * 14, 2), 3.25)
check(close(ref.resize_pos_embed(const, 14, 32), np.full((32 * 32, 2), 3.25)), "bicubic reproduces constants (border clamp)")
# Analytic first moment of the cubic-convolution kernel: for a linear ramp f(i) = i, the
# interpolant at src (no clamped tap) is src + m(t), t = frac(src), m(t) = -(2A+1) t (1-t) (1-2t)
# (zero only for A = -0.5). Checks A = -0.75 and src = (dst + 0.5) * 14/32.1 - 0.5 together.
ii, jj = np.meshgrid(np.arange(14), np.arange(14), indexing="ij")
lin = (0.7 * ii - 1.3 * jj + 2.0).reshape(-1, 1)
out = ref.resize_pos_embed(lin, 14, 32).reshape(32, 32)
src = (np.arange(32) + 0.5) * 14 / 32.1 - 0.5
t = src - np.floor(src)
eff = src - (2 * -0.75 + 1) * t * (1 - t) * (1 - 2 * t)
inner = (np.floor(src) - 1 >= 0) & (np.floor(src) + 2 <= 13)
want = 0.7 * eff[:, None] - 1.3 * eff[None, :] + 2.0
check(inner.sum() > 20 and close(out[np.ix_(inner, inner)], want[np.ix_(inner, inner)], 1e-12),
      "bicubic on a linear ramp = analytic Keys moment at the 32.1/14 source coordinates")

# --- ConvTranspose 2x2/s2 and patch embedding against direct loops ------------------------
x = rng.normal(size=(6, 3, 4))
w = rng.normal(size=(6, 5, 2, 2))
b = rng.normal(size=5)
loop = np.zeros((5, 6, 8))
for o in range(5):
    for i in range(3):
        for j in range(4):
            for a_ in range(2):
                for b_ in range(2):
                    loop[o, 2 * i + a_, 2 * j + b_] = b[o] + sum(x[c, i, j] * w[c, o, a_, b_] for c in range(6))
check(close(ref.conv_transpose_2x2(x, w, b), loop), "ConvTranspose2d 2x2/s2 = direct loop (non-square input)")

img = rng.normal(size=(2, 3, 8, 8))
wp = rng.normal(size=(5, 3, 4, 4))
bp = rng.normal(size=5)
loop = np.zeros((2, 4, 5))
for k in range(2):
    for r in range(2):
        for c in range(2):
            for o in range(5):
                loop[k, r * 2 + c, o] = bp[o] + np.sum(img[k, :, 4 * r:4 * r + 4, 4 * c:4 * c + 4] * wp[o])
check(close(ref.patch_embed(img, wp, bp, 4), loop), "patch embedding reshape+matmul = strided conv loop")

# --- attention, LayerNorm, GELU ---------------------------------------------------------
q, k, v = rng.normal(size=(5, 8)), rng.normal(size=(7, 8)), rng.normal(size=(7, 8))
loop = np.zeros((5, 8))
for h in range(2):
    sl = slice(4 * h, 4 * h + 4)
    for i in range(5):
        s = np.array([np.dot(q[i, sl], k[j, sl]) / 2.0 for j in range(7)])
        p = np.exp(s) / np.exp(s).sum()
        loop[i, sl] = sum(p[j] * v[j, sl] for j in range(7))
check(close(ref.attention(q, k, v, 2), loop), "multi-head attention = per-query loop")
check(close(ref.attention(q, k, v, 2, max_scores=2 * 7 * 2), loop), "chunked attention (2 queries per chunk) = per-query loop")
z = rng.normal(size=(4, 9)) * 3 + 1
ln = ref.layer_norm(z, np.ones(9), np.zeros(9), 1e-12)
check(close(ln.mean(-1), np.zeros(4), 1e-12) and close(ln.var(-1), np.ones(4), 1e-9), "LayerNorm: zero mean, unit (biased) variance")
zz = np.linspace(-5, 5, 41)
check(close(ref.gelu(zz), [0.5 * t * (1 + math.erf(t / math.sqrt(2))) for t in zz], 1e-14), "GELU is the erf form")

# --- end to end on random weights of a micro config ---------------------------------------
MICRO = {"name": "micro", "input_res": 32, "patch": 8, "pos_grid": 3, "enc_dim": 16, "enc_layers": 2,
         "enc_heads": 2, "enc_mlp": 24, "enc_eps": 1e-12, "camera_dim": 16, "tf_dim": 12, "tf_layers": 2,
         "tf_heads": 3, "tf_mlp": 20, "triplane_low_res": 3, "triplane_dim": 4, "mlp_hidden": 8,
         "grid_res": 16, "grid_scale": 2.1}


def random_weights(cfg, seed):
    r = np.random.default_rng(seed)
    return {n: (r.normal(size=s) * (0.3 if len(s) > 1 else 0.1) + (1.0 if n.endswith("norm1.weight") else 0.0)).astype(np.float32)
            for n, s in cc.expected_keys(cfg)}


Wf = random_weights(MICRO, 7)
W = {k: v.astype(np.float64) for k, v in Wf.items()}
K = 3
images = rng.uniform(0, 1, size=(K, 32, 32, 3))
cams = rng.normal(size=(K, 16))
pts = rng.uniform(-1.1, 1.1, size=(50, 3))
rec = ref.run(W, MICRO, images, cams, pts)
T = (32 // 8) ** 2 + 1
check(rec["tokens"].shape == (K * T, 16) and rec["planes"].shape == (3, 4, 6, 6) and rec["sdf"].shape == (50,)
      and rec["rgb"].shape == (50, 3) and rec["material"].shape == (50, 2), "output shapes")
check(np.all(rec["rgb"] > -0.001) and np.all(rec["rgb"] < 1.001), "rgb within (-0.001, 1.001)")
perm = [2, 0, 1]
rec_p = ref.run(W, MICRO, images[perm], cams[perm], pts)
check(close(rec_p["tokens"].reshape(K, T, -1), rec["tokens"].reshape(K, T, -1)[perm], 1e-12),
      "views are encoded independently (permuting views permutes token blocks)")
check(close(rec_p["planes"], rec["planes"], 1e-10), "planes do not depend on view order (cross-attention over all tokens)")
cams2 = cams.copy()
cams2[1] += 0.5
rec_c = ref.run(W, MICRO, images, cams2, pts)
tk, tc = rec["tokens"].reshape(K, T, -1), rec_c["tokens"].reshape(K, T, -1)
check(close(tk[[0, 2]], tc[[0, 2]]) and not close(tk[1], tc[1], 1e-6), "a camera modulates its own view only")
# With CLS/pos/patch weights zero and every layer's output projections zero, tokens are the final
# LayerNorm of zeros = its bias: checks the residual wiring of the adaLN layers.
W0 = dict(W)
for n in W0:
    if n.startswith("encoder.model.") and ("output.dense" in n or "embeddings" in n):
        W0[n] = np.zeros_like(W0[n])
r0 = ref.run(W0, MICRO, images, cams, pts, stage="encoder")
check(close(r0["tokens"], np.broadcast_to(W["encoder.model.layernorm.bias"], r0["tokens"].shape)), "encoder residual wiring")
# Points at plane-pixel centres read the planes exactly: point (x, y, z) at centres -> features.
planes = rec["planes"]
R2 = 6
cx = lambda i: (2 * i + 1) / R2 - 1
p1 = np.array([[cx(1), cx(4), cx(2)]])
f = ref.sample_triplane(planes, p1)[0]
want = np.concatenate([planes[0][:, 4, 1], planes[1][:, 2, 1], planes[2][:, 4, 2]])
check(close(f, want), "triplane features: planes xy, xz, zy; first coordinate = column")

# --- CLI: weights from safetensors with metadata, bf16 and prefix handling ------------------
with tempfile.TemporaryDirectory() as d:
    from safetensors.numpy import save_file, load_file
    wpath = os.path.join(d, "w.safetensors")
    save_file({k: np.ascontiguousarray(v) for k, v in Wf.items()}, wpath, metadata={"dimer_config": json.dumps(MICRO)})
    for name, arr in (("images", images), ("cameras", cams), ("points", pts)):
        np.save(os.path.join(d, name + ".npy"), arr)
    outp = os.path.join(d, "out.npz")
    cmd = [sys.executable, os.path.join(HERE, "reference_dimer.py"), "--weights", wpath, "--images", os.path.join(d, "images.npy"),
           "--cameras", os.path.join(d, "cameras.npy"), "--points", os.path.join(d, "points.npy"), "--out", outp, "--intermediates"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    check(r.returncode == 0, f"CLI runs with the config from metadata ({r.stderr.strip()[-300:]})")
    if r.returncode == 0:
        z = np.load(outp)
        rec32 = ref.run({k: v.astype(np.float64) for k, v in Wf.items()}, MICRO, images, cams, pts)
        check(all(close(z[k], rec32[k]) for k in ref.FINAL), "CLI outputs = in-process run")
        check("enc_layer_1" in z and "tf_layer_1" in z and "pos_embed_resized" in z and "features" in z, "CLI --intermediates")
        # --tokens-in restarts at the triplane transformer
        np.save(os.path.join(d, "tok.npy"), z["tokens"])
        r2 = subprocess.run([sys.executable, os.path.join(HERE, "reference_dimer.py"), "--weights", wpath, "--tokens-in",
                             os.path.join(d, "tok.npy"), "--points", os.path.join(d, "points.npy"), "--out", outp + "2.npz"],
                            capture_output=True, text=True)
        check(r2.returncode == 0 and close(np.load(outp + "2.npz")["sdf"], z["sdf"]), "CLI --tokens-in")

    # converter: prefixed npz with an lpips tensor -> safetensors with the config
    npz = os.path.join(d, "ck.npz")
    items = {cc.PREFIX + k: v for k, v in Wf.items()}
    items["lpips.net.slice1.0.weight"] = np.ones((2, 2), np.float32)
    np.savez(npz, **items)
    cfgp = os.path.join(d, "micro.json")
    with open(cfgp, "w") as fh:
        json.dump(MICRO, fh)
    conv = lambda src, dst, *extra: subprocess.run([sys.executable, os.path.join(HERE, "convert_checkpoint.py"), src, dst,
                                                    "--config-json", cfgp, *extra], capture_output=True, text=True)
    dst = os.path.join(d, "conv.safetensors")
    r = conv(npz, dst)
    check(r.returncode == 0 and "lpips" in r.stderr, f"converter: prefix stripped, lpips ignored with a note ({r.stderr.strip()[-200:]})")
    if r.returncode == 0:
        back = load_file(dst)
        check(set(back) == set(Wf) and all(np.array_equal(back[k], Wf[k]) for k in Wf), "converter: values unchanged")
        from safetensors import safe_open
        with safe_open(dst, framework="np") as fh:
            check(json.loads(fh.metadata()["dimer_config"]) == MICRO, "converter: dimer_config metadata")
    r = conv(npz, dst + ".f16", "--dtype", "f16")
    check(r.returncode == 0 and load_file(dst + ".f16")["transformer.pos_embed"].dtype == np.float16, "converter --dtype f16")
    bad = dict(items)
    del bad[cc.PREFIX + "transformer.norm.bias"]
    bad[cc.PREFIX + "transformer.extra.weight"] = np.zeros(3, np.float32)
    bad[cc.PREFIX + "transformer.deconv.bias"] = np.zeros(5, np.float32)
    nanw = bad[cc.PREFIX + "transformer.pos_embed"].copy()
    nanw[0, 0, 0] = np.nan
    bad[cc.PREFIX + "transformer.pos_embed"] = nanw
    bad[cc.PREFIX + "synthesizer.decoder.net_sdf.6.bias"] = np.zeros(1, np.int32)
    np.savez(npz, **bad)
    r = conv(npz, os.path.join(d, "bad.safetensors"))
    msg = r.stderr
    check(r.returncode == 1 and npz in msg and "missing `transformer.norm.bias`" in msg and "unexpected `transformer.extra.weight`" in msg
          and "`transformer.deconv.bias` has shape [5], expected [4]" in msg and "`transformer.pos_embed`: 1 NaN" in msg
          and "net_sdf.6.bias` has dtype int32" in msg and not os.path.exists(os.path.join(d, "bad.safetensors")),
          f"converter lists every problem and writes nothing ({msg.strip()[-400:]})")
    ck = os.path.join(d, "DiMeR_geometry.ckpt")
    open(ck, "wb").write(b"PK\x03\x04 not really")
    r = conv(ck, os.path.join(d, "x.safetensors"))
    try:
        import torch  # noqa: F401
        has_torch = True
    except ImportError:
        has_torch = False
    check(r.returncode == 1 and (has_torch or "needs PyTorch" in r.stderr), f".ckpt without torch: clear message ({r.stderr.strip()[-200:]})")

print(f"{'FAILED: ' + str(len(FAILED)) if FAILED else 'all reference checks passed'}")
sys.exit(1 if FAILED else 0)
