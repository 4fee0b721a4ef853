#!/usr/bin/env python3
"""Independent autodiff gradient of dimer's geometry loss: tools/reference_dimer.py (the float64
numpy reference written from the design notes) ported to jax.numpy, differentiated by `jax.grad`.

    python3 tools/jax_geometry_loss.py --weights W.safetensors --sample S.safetensors \
        [--out GRADS.safetensors] [--compare OURS.safetensors] [--rtol 2e-4] [--all]
    python3 tools/jax_geometry_loss.py --weights W.safetensors --sample S.safetensors --bench \
        [--repeat 5] [--lr 4e-4] [--clip 1.0]

The loss is dimer's `train::geometry::geometry_loss` (paper §3.2, its 3-D terms):
    L_g   = w_sdf · L_sdf + w_eik · L_eik
    L_sdf = mean over the (N+1)³ grid vertices v = (i/N − 0.5)·scale, flat index
            ix·(N+1)² + iy·(N+1) + iz, of (SDF(v) − SDF_gt(v))²
    L_eik = mean over the points x of (sqrt(‖g(x)‖² + 1e-12) − 1)², g_k = (SDF(x + h e_k) −
            SDF(x − h e_k)) / 2h (central differences; with w_eik = 0 or no points, L_eik is off)
where SDF is the whole geometry network: encoder ViT with adaLN camera conditioning on the K
normal maps, triplane transformer, deconv, triplane sampling and the net_sdf head.

Sample file (safetensors, f32): `normals` [K, S, S, 3] in [0, 1], `cameras` [K, 16], `sdf`
[(N+1)³] (grid order above), `points` [M, 3] (eikonal points; M may be 0); metadata
`dimer_sample` = JSON {"grid_n": N, "grid_scale": s, "eik_h": h, "w_sdf": a, "w_eik": b}.
An .npz with the same four arrays and the five scalars as 0-d arrays works too.

Gradient mode (float64, `jax_enable_x64`): prints the loss terms, writes every weight's gradient
to --out (F64; the weights the loss does not reach, net_rgb and net_material, get zeros) with
metadata `dimer_loss` = JSON {"loss", "l_sdf", "l_eik"}. --compare reads the gradients under test
(a safetensors file of f32 tensors named as the weights, metadata `dimer_loss` as above; a
weight it lacks is taken as "no gradient") and prints per tensor the max abs error, the relative
error ‖a − b‖/‖b‖ and the cosine, worst first; exits 1 when a tensor exceeds the tolerance
‖a − b‖ ≤ rtol·‖b‖. A tensor whose JAX gradient is zero but for f64 round-off (‖b‖ ≤ zero·‖G‖,
‖G‖ the global norm; e.g. the attention key biases, to which softmax is invariant) must have
‖a‖ ≤ atol·‖G‖; a tensor missing from OURS must have an all-zero JAX gradient; the loss terms
must agree to rtol_loss. The defaults suit a float32 GPU implementation against float64 (see
docs/training-checks.md for the measured errors they bound).

Bench mode (float32, jit): one training step, value_and_grad of L_g + global-norm clipping +
AdamW (β 0.9/0.95, eps 1e-8, weight decay 0.01 on weight matrices only, as dimer's trainer), timed
warm (compile excluded) as the best of --repeat calls; prints one JSON line (step_s: the best
wall time; cpu_s_per_step: this process's CPU seconds, all threads, per step).

Exit status: 0 ok, 1 failure or mismatch, 77 when jax, numpy or safetensors cannot be imported.
"""
import argparse
import json
import math
import os
import sys
import time

try:
    import numpy as np
    from safetensors import safe_open
    from safetensors.numpy import save_file
    import jax
    import jax.numpy as jnp
except ImportError as e:
    print(f"SKIP: {e} (pip install jax numpy safetensors)", file=sys.stderr)
    sys.exit(77)

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import reference_dimer as ref  # noqa: E402  (weights loading, the bicubic resize matrix)

SAMPLE_KEYS = ("grid_n", "grid_scale", "eik_h", "w_sdf", "w_eik")
GEOMETRY_SKIP = ("net_rgb", "net_material")


# ----------------------------------------------------------------------------- inputs

def load_sample(path):
    """(arrays {normals, cameras, sdf, points} as float64 numpy, scalars dict)."""
    if path.endswith(".npz"):
        d = np.load(path)
        arrays = {k: np.asarray(d[k], np.float64) for k in ("normals", "cameras", "sdf", "points")}
        scalars = {k: d[k].item() for k in SAMPLE_KEYS}
    else:
        with safe_open(path, framework="np") as f:
            meta = f.metadata() or {}
            arrays = {k: np.asarray(f.get_tensor(k), np.float64) for k in ("normals", "cameras", "sdf", "points")}
        if "dimer_sample" not in meta:
            raise ValueError(f"{path}: no `dimer_sample` metadata")
        scalars = json.loads(meta["dimer_sample"])
    missing = [k for k in SAMPLE_KEYS if k not in scalars]
    if missing:
        raise ValueError(f"{path}: sample lacks {missing}")
    scalars["grid_n"] = int(scalars["grid_n"])
    n1 = scalars["grid_n"] + 1
    if arrays["sdf"].shape != (n1 ** 3,):
        raise ValueError(f"{path}: sdf must be [{n1 ** 3}] for grid_n {n1 - 1}, got {list(arrays['sdf'].shape)}")
    pts = arrays["points"].reshape(-1, 3) if arrays["points"].size else np.zeros((0, 3))
    arrays["points"] = pts
    return arrays, scalars


def read_tensors(path):
    """({name: float64 array}, metadata dict)."""
    with safe_open(path, framework="np") as f:
        meta = f.metadata() or {}
        return {k: np.asarray(f.get_tensor(k), np.float64) for k in f.keys()}, meta


# ----------------------------------------------------------------------------- network (jnp port)

def layer_norm(x, w, b, eps):
    mu = x.mean(axis=-1, keepdims=True)
    var = ((x - mu) ** 2).mean(axis=-1, keepdims=True)  # biased, as torch
    return (x - mu) / jnp.sqrt(var + eps) * w + b


def gelu(x):
    return 0.5 * x * (1.0 + jax.scipy.special.erf(x / math.sqrt(2.0)))  # exact (erf) GELU


def linear(x, w, b=None):
    y = x @ w.T
    return y if b is None else y + b


def attention(q, k, v, heads):
    """softmax(Q K^T / sqrt(hd)) V per head over the last two axes: q [..., Lq, D], k, v
    [..., Lk, D] -> [..., Lq, D]."""
    *lead, lq, dim = q.shape
    hd = dim // heads
    split = lambda t: t.reshape(*t.shape[:-1], heads, hd).swapaxes(-2, -3)  # [..., H, L, hd]
    s = split(q) @ split(k).swapaxes(-1, -2) / math.sqrt(hd)
    o = jax.nn.softmax(s, axis=-1) @ split(v)
    return o.swapaxes(-2, -3).reshape(*lead, lq, dim)


def encoder(W, c, images, cameras, pos_resize):
    """ViT encoder with adaLN camera modulation, all K views at once: [K*T, D]."""
    k, h, wd, _ = images.shape
    d, eps, heads, patch = c["enc_dim"], c["enc_eps"], c["enc_heads"], c["patch"]
    e = "encoder.model"
    x = (2.0 * images - 1.0).transpose(0, 3, 1, 2)  # DINO mean = std = 0.5; [K, 3, H, W]
    ph, pw = h // patch, wd // patch
    cols = x.reshape(k, 3, ph, patch, pw, patch).transpose(0, 2, 4, 1, 3, 5).reshape(k, ph * pw, -1)
    pw_ = W[f"{e}.embeddings.patch_embeddings.projection.weight"]
    tok = cols @ pw_.reshape(pw_.shape[0], -1).T + W[f"{e}.embeddings.patch_embeddings.projection.bias"]
    cls = jnp.broadcast_to(W[f"{e}.embeddings.cls_token"].reshape(1, 1, d), (k, 1, d))
    tok = jnp.concatenate([cls, tok], axis=1)
    pos = W[f"{e}.embeddings.position_embeddings"].reshape(-1, d)
    g = c["pos_grid"]
    if pos_resize is None:
        pos_patch = pos[1:]
    else:  # the bicubic "+0.1" resize is linear in the embeddings: M_y · grid · M_x^T
        pos_patch = jnp.einsum("yi,ijd,xj->yxd", pos_resize, pos[1:].reshape(g, g, d), pos_resize).reshape(-1, d)
    tok = tok + jnp.concatenate([pos[:1], pos_patch], axis=0)[None]
    cam = linear(jax.nn.silu(linear(cameras, W["encoder.camera_embedder.0.weight"], W["encoder.camera_embedder.0.bias"])),
                 W["encoder.camera_embedder.2.weight"], W["encoder.camera_embedder.2.bias"])
    for i in range(c["enc_layers"]):
        l = f"{e}.encoder.layer.{i}"
        mod = linear(jax.nn.silu(cam), W[f"{l}.adaLN_modulation.1.weight"], W[f"{l}.adaLN_modulation.1.bias"])
        shift_msa, scale_msa, shift_mlp, scale_mlp = (m[:, None, :] for m in jnp.split(mod, 4, axis=1))
        hh = layer_norm(tok, W[f"{l}.layernorm_before.weight"], W[f"{l}.layernorm_before.bias"], eps)
        hh = hh * (1 + scale_msa) + shift_msa
        at = f"{l}.attention.attention"
        q = linear(hh, W[f"{at}.query.weight"], W[f"{at}.query.bias"])
        kk = linear(hh, W[f"{at}.key.weight"], W[f"{at}.key.bias"])
        vv = linear(hh, W[f"{at}.value.weight"], W[f"{at}.value.bias"])
        tok = tok + linear(attention(q, kk, vv, heads), W[f"{l}.attention.output.dense.weight"],
                           W[f"{l}.attention.output.dense.bias"])
        hh = layer_norm(tok, W[f"{l}.layernorm_after.weight"], W[f"{l}.layernorm_after.bias"], eps)
        hh = hh * (1 + scale_mlp) + shift_mlp
        tok = tok + linear(gelu(linear(hh, W[f"{l}.intermediate.dense.weight"], W[f"{l}.intermediate.dense.bias"])),
                           W[f"{l}.output.dense.weight"], W[f"{l}.output.dense.bias"])
    tok = layer_norm(tok, W[f"{e}.layernorm.weight"], W[f"{e}.layernorm.bias"], eps)
    return tok.reshape(-1, d)


def triplane(W, c, cond):
    """Triplane transformer + ConvTranspose(2, 2): cond [K*T, D] -> planes [3, C, 2R, 2R]."""
    t, heads, r = c["tf_dim"], c["tf_heads"], c["triplane_low_res"]
    x = W["transformer.pos_embed"].reshape(3 * r * r, t)
    for j in range(c["tf_layers"]):
        l = f"transformer.layers.{j}"
        h = layer_norm(x, W[f"{l}.norm1.weight"], W[f"{l}.norm1.bias"], 1e-5)
        q = h @ W[f"{l}.cross_attn.q_proj_weight"].T
        k = cond @ W[f"{l}.cross_attn.k_proj_weight"].T
        v = cond @ W[f"{l}.cross_attn.v_proj_weight"].T
        x = x + attention(q, k, v, heads) @ W[f"{l}.cross_attn.out_proj.weight"].T
        h = layer_norm(x, W[f"{l}.norm2.weight"], W[f"{l}.norm2.bias"], 1e-5)
        qkv = h @ W[f"{l}.self_attn.in_proj_weight"].T
        x = x + attention(qkv[:, :t], qkv[:, t:2 * t], qkv[:, 2 * t:], heads) @ W[f"{l}.self_attn.out_proj.weight"].T
        h = layer_norm(x, W[f"{l}.norm3.weight"], W[f"{l}.norm3.bias"], 1e-5)
        x = x + linear(gelu(linear(h, W[f"{l}.mlp.0.weight"], W[f"{l}.mlp.0.bias"])), W[f"{l}.mlp.3.weight"],
                       W[f"{l}.mlp.3.bias"])
    x = layer_norm(x, W["transformer.norm.weight"], W["transformer.norm.bias"], 1e-6)
    grid = x.reshape(3, r, r, t).transpose(0, 3, 1, 2)  # token = plane*R^2 + row*R + col -> [3, T, R, R]
    wd, bd = W["transformer.deconv.weight"], W["transformer.deconv.bias"]  # [T, C, 2, 2], [C]
    # ConvTranspose2d(k=2, s=2): out[o, 2i+a, 2j+b] = bias[o] + sum_c x[c, i, j] w[c, o, a, b]
    y = jnp.einsum("pcij,coab->poiajb", grid, wd).reshape(3, wd.shape[1], 2 * r, 2 * r)
    return y + bd[None, :, None, None]


def grid_sample(plane, gx, gy):
    """F.grid_sample(bilinear, zeros padding, align_corners=False) of plane [C, H, W] at
    normalised gx (width), gy (height), each [M] -> [M, C]. Rows of the [H*W, C] plane are
    gathered (their gradient is a row scatter-add)."""
    c, h, w = plane.shape
    flat = plane.reshape(c, h * w).T
    px = ((gx + 1) * w - 1) / 2
    py = ((gy + 1) * h - 1) / 2
    x0, y0 = jnp.floor(px), jnp.floor(py)
    fx, fy = px - x0, py - y0
    x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
    out = 0.0
    for dx, wx in ((0, 1 - fx), (1, fx)):
        for dy, wy in ((0, 1 - fy), (1, fy)):
            xi, yi = x0 + dx, y0 + dy
            ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
            idx = jnp.clip(yi, 0, h - 1) * w + jnp.clip(xi, 0, w - 1)
            out = out + flat[idx] * jnp.where(ok, wx * wy, 0.0)[:, None]
    return out


def sdf_head(W, planes, pts):
    """net_sdf at pts [M, 3] (triplane frame; planes xy, xz, zy): [M]."""
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    f = jnp.concatenate([grid_sample(planes[0], x, y), grid_sample(planes[1], x, z),
                         grid_sample(planes[2], z, y)], axis=1)
    p = "synthesizer.decoder.net_sdf"
    for i in (0, 2, 4):
        f = jax.nn.relu(linear(f, W[f"{p}.{i}.weight"], W[f"{p}.{i}.bias"]))
    return linear(f, W[f"{p}.6.weight"], W[f"{p}.6.bias"])[:, 0]


# ----------------------------------------------------------------------------- loss

def grid_points(n, scale):
    """The (N+1)³ vertices (i/N − 0.5)·scale, flat index ix·(N+1)² + iy·(N+1) + iz: [(N+1)³, 3]."""
    v = (np.arange(n + 1) / n - 0.5) * scale
    ix, iy, iz = np.meshgrid(v, v, v, indexing="ij")
    return np.stack([ix.ravel(), iy.ravel(), iz.ravel()], axis=1)


def eikonal_queries(points, h):
    """[6M, 3]: per point x + h e_k, x − h e_k for k = 0, 1, 2."""
    q = np.repeat(points[:, None, :], 6, axis=1)
    for k in range(3):
        q[:, 2 * k, k] += h
        q[:, 2 * k + 1, k] -= h
    return q.reshape(-1, 3)


def planes_fn(c):
    """planes(W, normals, cameras) -> [3, C, 2R, 2R]: encoder, triplane transformer, deconv."""
    g, p = c["pos_grid"], c["input_res"] // c["patch"]
    pos_resize = None if g == p else ref.bicubic_matrix(g, p, (p + 0.1) / g)

    def planes(W, normals, cameras):
        pr = None if pos_resize is None else jnp.asarray(pos_resize, normals.dtype)
        return triplane(W, c, encoder(W, c, normals, cameras, pr))

    return planes


def make_loss(c, scalars, has_eik):
    """loss(W, inputs) -> (L_g, (L_sdf, L_eik)); inputs: normals, cameras, sdf, grid, eik."""
    planes_of = planes_fn(c)
    h = scalars["eik_h"]
    w_sdf, w_eik = scalars["w_sdf"], scalars["w_eik"]

    def loss(W, x):
        planes = planes_of(W, x["normals"], x["cameras"])
        if not has_eik:
            l_sdf = jnp.mean((sdf_head(W, planes, x["grid"]) - x["sdf"]) ** 2)
            return w_sdf * l_sdf, (l_sdf, jnp.zeros_like(l_sdf))
        n = x["grid"].shape[0]  # one head query for both terms (a smaller graph to compile)
        f = sdf_head(W, planes, jnp.concatenate([x["grid"], x["eik"]]))
        l_sdf = jnp.mean((f[:n] - x["sdf"]) ** 2)
        f = f[n:].reshape(-1, 3, 2)
        grad = (f[:, :, 0] - f[:, :, 1]) / (2 * h)
        norm = jnp.sqrt(jnp.sum(grad * grad, axis=1) + 1e-12)
        l_eik = jnp.mean((norm - 1.0) ** 2)
        return w_sdf * l_sdf + w_eik * l_eik, (l_sdf, l_eik)

    return loss


def prepare(W, cfg, arrays, scalars, dtype):
    has_eik = scalars["w_eik"] != 0 and len(arrays["points"]) > 0
    x = {
        "normals": arrays["normals"], "cameras": arrays["cameras"], "sdf": arrays["sdf"],
        "grid": grid_points(scalars["grid_n"], scalars["grid_scale"]),
    }
    if has_eik:
        x["eik"] = eikonal_queries(arrays["points"], scalars["eik_h"])
    x = {k: jnp.asarray(v, dtype) for k, v in x.items()}
    Wj = {k: jnp.asarray(v, dtype) for k, v in W.items()}
    return Wj, x, make_loss(cfg, scalars, has_eik)


def check_inputs(cfg, arrays):
    k, s = arrays["normals"].shape[0], cfg["input_res"]
    if arrays["normals"].shape != (k, s, s, 3):
        raise ValueError(f"normals must be [K, {s}, {s}, 3], got {list(arrays['normals'].shape)}")
    if arrays["cameras"].shape != (k, cfg["camera_dim"]):
        raise ValueError(f"cameras must be [{k}, {cfg['camera_dim']}], got {list(arrays['cameras'].shape)}")


# ----------------------------------------------------------------------------- comparison

def compare(ours, meta, jax_grads, jax_loss, a):
    """Prints the table; returns the list of failures."""
    fails = []
    gnorm = math.sqrt(sum(float(np.sum(g * g)) for g in jax_grads.values()))
    rows, zeros = [], []
    for name, b in jax_grads.items():
        if name not in ours:
            if np.any(b != 0):
                fails.append(f"{name}: no gradient in ours, JAX's has norm {np.linalg.norm(b):.3e}")
            continue
        o = ours[name]
        if o.shape != b.shape:
            fails.append(f"{name}: shape {list(o.shape)} vs JAX {list(b.shape)}")
            continue
        d = o - b
        nb, no, nd = np.linalg.norm(b), np.linalg.norm(o), np.linalg.norm(d)
        cos = float(np.sum(o * b) / (no * nb)) if no > 0 and nb > 0 else (1.0 if no == nb else 0.0)
        mx, mb = float(np.max(np.abs(d), initial=0)), float(np.max(np.abs(b), initial=0))
        if nb <= a.zero * gnorm:  # analytically zero (f64 round-off): ours must be f32 noise
            ok = no <= a.atol * gnorm
            zeros.append((name, no))
            if not ok:
                fails.append(f"{name}: JAX's gradient is zero (‖·‖ {nb:.1e}), ours has norm {no:.3e}")
            continue
        rel = nd / nb
        ok = rel <= a.rtol
        rows.append((rel, name, mx, mb, cos, nb, ok))
        if not ok:
            fails.append(f"{name}: rel {rel:.3e}, cos {cos:.8f}, ‖JAX‖ {nb:.3e}")
    for name in ours:
        if name not in jax_grads:
            fails.append(f"{name}: in ours but not a weight of the model")
    skipped = [n for n in jax_grads if n not in ours and not np.any(jax_grads[n] != 0)]
    rows.sort(reverse=True)
    groups = sorted({n.rsplit(".", 2)[0] for n in skipped})
    print(f"{len(rows)} tensors compared, {len(zeros)} with a zero gradient, {len(skipped)} without a gradient in "
          f"ours and all-zero in JAX ({', '.join(groups) or 'none'}); global ‖JAX grad‖ {gnorm:.4e}")
    print(f"tolerance: ‖ours − jax‖ ≤ {a.rtol:g}·‖jax‖; where ‖jax‖ ≤ {a.zero:g}·‖G‖ (zero but for "
          f"round-off), ‖ours‖ ≤ {a.atol:g}·‖G‖")
    for name, no in zeros:
        print(f"zero gradient (JAX ‖·‖ ≤ {a.zero:g}·‖G‖): ours ‖·‖ {no:.3e} = {no / gnorm:.1e}·‖G‖  {name}")
    print(f"{'rel err':>10} {'max|err|':>10} {'max|jax|':>10} {'‖jax‖':>10} {'1 − cos':>9}  tensor")
    shown = rows if a.all else rows[: a.worst]
    for rel, name, mx, mb, cos, nb, ok in shown:
        print(f"{rel:10.3e} {mx:10.3e} {mb:10.3e} {nb:10.3e} {1 - cos:9.2e}  {name}{'' if ok else '   <-- FAIL'}")
    if not a.all and len(rows) > a.worst:
        print(f"... {len(rows) - a.worst} more (--all lists every tensor)")
    if rows:
        rels = np.array([r[0] for r in rows])
        print(f"relative error: median {np.median(rels):.3e}, max {rels.max():.3e}; min cos {min(r[4] for r in rows):.10f}")
    if "dimer_loss" in meta:
        ol = json.loads(meta["dimer_loss"])
        for key, jv in zip(("loss", "l_sdf", "l_eik"), jax_loss):
            if key in ol:
                err = abs(ol[key] - jv) / max(abs(jv), 1e-30)
                print(f"{key}: ours {ol[key]:.9e}, JAX {jv:.9e}, rel {err:.2e}")
                if err > a.rtol_loss:
                    fails.append(f"{key}: ours {ol[key]} vs JAX {jv} (rel {err:.2e} > {a.rtol_loss:g})")
    return fails


# ----------------------------------------------------------------------------- self-check

def self_check(W, Wj, cfg, arrays, scalars, x, jax_loss):
    """The port against tools/reference_dimer.py (numpy, float64, per-view loops): the SDF on the
    grid and at the eikonal queries, and L_sdf, L_eik computed from the numpy SDF. Returns the
    list of failures."""
    fails = []
    pts = np.asarray(x["grid"])
    if "eik" in x:
        pts = np.concatenate([pts, np.asarray(x["eik"])])
    rec = ref.run(W, cfg, arrays["normals"], arrays["cameras"], pts)
    sdf_np = rec["sdf"]
    n_grid = len(x["grid"])
    planes = planes_fn(cfg)(Wj, x["normals"], x["cameras"])
    sdf_jax = np.asarray(sdf_head(Wj, planes, jnp.asarray(pts)))
    err = np.max(np.abs(sdf_jax - sdf_np)) / max(np.max(np.abs(sdf_np)), 1e-30)
    print(f"self-check: JAX vs numpy reference SDF at {len(pts)} points: max |diff| {err:.2e} of max |SDF|")
    if err > 1e-10:
        fails.append(f"self-check: SDF differs from reference_dimer.py by {err:.2e} of its scale")
    l_sdf = np.mean((sdf_np[:n_grid] - arrays["sdf"]) ** 2)
    l_eik = 0.0
    if "eik" in x:
        f = sdf_np[n_grid:].reshape(-1, 3, 2)
        g = (f[:, :, 0] - f[:, :, 1]) / (2 * scalars["eik_h"])
        l_eik = np.mean((np.sqrt((g ** 2).sum(1) + 1e-12) - 1) ** 2)
    for key, npv, jv in (("L_sdf", l_sdf, jax_loss[1]), ("L_eik", l_eik, jax_loss[2])):
        e = abs(npv - jv) / max(abs(npv), 1e-30)
        print(f"self-check: {key} numpy {npv:.12e}, JAX {jv:.12e}, rel {e:.1e}")
        if e > 1e-10:
            fails.append(f"self-check: {key} numpy {npv} vs JAX {jv}")
    return fails


# ----------------------------------------------------------------------------- bench

def decays(name):
    """dimer's train::optim::decays: weight decay on weight matrices only."""
    n = name.lower()
    return not (n.endswith(".bias") or "norm" in n or "pos_embed" in n or "position_embeddings" in n or "cls_token" in n)


def bench(W, cfg, arrays, scalars, a):
    Wj, x, loss = prepare({k: v for k, v in W.items() if not any(s in k for s in GEOMETRY_SKIP)}, cfg, arrays, scalars,
                          jnp.float32)
    b1, b2, eps, wd = 0.9, 0.95, 1e-8, 0.01
    mask = {k: decays(k) for k in Wj}

    @jax.jit
    def step(params, m, v, t, x):
        (val, terms), g = jax.value_and_grad(loss, has_aux=True)(params, x)
        norm = jnp.sqrt(sum(jnp.sum(gi * gi) for gi in jax.tree_util.tree_leaves(g)))
        s = jnp.where((a.clip > 0) & (norm > a.clip), a.clip / norm, 1.0)
        c1, c2 = 1 - b1 ** t, 1 - b2 ** t
        new_p, new_m, new_v = {}, {}, {}
        for k in params:
            gk = g[k] * s
            mk = b1 * m[k] + (1 - b1) * gk
            vk = b2 * v[k] + (1 - b2) * gk * gk
            pk = params[k] * (1 - a.lr * wd) if mask[k] else params[k]
            new_p[k] = pk - a.lr * (mk / c1) / (jnp.sqrt(vk / c2) + eps)
            new_m[k], new_v[k] = mk, vk
        return new_p, new_m, new_v, val, norm

    m = {k: jnp.zeros_like(p) for k, p in Wj.items()}
    v = {k: jnp.zeros_like(p) for k, p in Wj.items()}
    t0 = time.perf_counter()
    out = step(Wj, m, v, jnp.float32(1), x)
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - t0
    times, cpu = [], []
    p, m, v = out[0], out[1], out[2]
    for i in range(a.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        p, m, v, val, norm = step(p, m, v, jnp.float32(i + 2), x)
        jax.block_until_ready((p, val))
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    print(json.dumps({
        "jax": jax.__version__, "backend": jax.default_backend(), "devices": len(jax.devices()),
        "cpus": os.cpu_count(), "first_call_s": compile_s, "step_s": min(times), "times": times,
        "cpu_s_per_step": sum(cpu) / len(cpu),
        "loss": float(val), "grad_norm": float(norm), "eik_points": int(len(arrays["points"])),
        "grid_n": scalars["grid_n"], "views": int(arrays["normals"].shape[0]),
    }))
    return 0


# ----------------------------------------------------------------------------- main

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--sample", required=True)
    ap.add_argument("--config-json")
    ap.add_argument("--out", help="write JAX's gradients (F64 safetensors)")
    ap.add_argument("--compare", metavar="OURS", help="gradients under test (safetensors)")
    ap.add_argument("--rtol", type=float, default=2e-4, help="bound on ‖ours − jax‖/‖jax‖ per tensor")
    ap.add_argument("--zero", type=float, default=1e-12,
                    help="a JAX gradient with ‖·‖ ≤ ZERO·‖G‖ is zero but for round-off (‖G‖: global norm)")
    ap.add_argument("--atol", type=float, default=1e-6, help="then ours must have ‖·‖ ≤ ATOL·‖G‖")
    ap.add_argument("--rtol-loss", type=float, default=1e-4)
    ap.add_argument("--worst", type=int, default=12, help="rows of the table")
    ap.add_argument("--all", action="store_true", help="list every tensor")
    ap.add_argument("--jax-in", metavar="GRADS", help="compare against JAX gradients written earlier by --out")
    ap.add_argument("--self-check", action="store_true", help="also check the port against reference_dimer.py")
    ap.add_argument("--bench", action="store_true")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--lr", type=float, default=4e-4)
    ap.add_argument("--clip", type=float, default=1.0)
    a = ap.parse_args(argv)
    try:
        W, cfg = ref.load_weights(a.weights)
        if a.config_json:
            with open(a.config_json) as f:
                cfg = json.load(f)
        if cfg is None:
            raise ValueError("no `dimer_config` metadata: pass --config-json")
        arrays, scalars = load_sample(a.sample)
        check_inputs(cfg, arrays)
    except (OSError, ValueError, KeyError) as e:
        print(f"jax_geometry_loss: {e}", file=sys.stderr)
        return 1
    if a.bench:
        return bench(W, cfg, arrays, scalars, a)

    jax.config.update("jax_enable_x64", True)
    if a.jax_in:
        grads, meta = read_tensors(a.jax_in)
        jl = json.loads(meta["dimer_loss"])
        jax_loss = (jl["loss"], jl["l_sdf"], jl["l_eik"])
    else:
        Wj, x, loss = prepare(W, cfg, arrays, scalars, jnp.float64)
        t0 = time.perf_counter()
        # A one-off evaluation: XLA's optimisation passes cost more compile time than they save.
        quick = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
        (val, (l_sdf, l_eik)), g = jax.jit(jax.value_and_grad(loss, has_aux=True), compiler_options=quick)(Wj, x)
        grads = {k: np.asarray(v, np.float64) for k, v in g.items()}
        jax_loss = (float(val), float(l_sdf), float(l_eik))
        print(f"JAX {jax.__version__} float64: L_g {jax_loss[0]:.9e} (L_sdf {jax_loss[1]:.9e}, "
              f"L_eik {jax_loss[2]:.9e}), {len(grads)} weight gradients in {time.perf_counter() - t0:.1f} s")
        if a.out:
            save_file(grads, a.out,
                      metadata={"dimer_loss": json.dumps(dict(zip(("loss", "l_sdf", "l_eik"), jax_loss)))})
        if a.self_check:
            fails = self_check(W, Wj, cfg, arrays, scalars, x, jax_loss)
            if fails:
                print("FAIL:\n  " + "\n  ".join(fails))
                return 1
    if a.compare:
        try:
            ours, meta = read_tensors(a.compare)
        except OSError as e:
            print(f"jax_geometry_loss: {a.compare}: {e}", file=sys.stderr)
            return 1
        fails = compare(ours, meta, grads, jax_loss, a)
        if fails:
            print(f"FAIL: {len(fails)} mismatches:\n  " + "\n  ".join(fails))
            return 1
        print("ok: every gradient within tolerance")
    return 0


if __name__ == "__main__":
    sys.exit(main())
