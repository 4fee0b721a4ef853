#!/usr/bin/env python3
"""Independent float64 numpy reference of the DiMeR geometry / texture network.

Written from ../shared/design/dimer-architecture.md §2.1-2.4, §3, §9 and the DiMeR paper, not
from dimer's Rust code. Both networks (geometry from normal maps, texture from RGB) have the same
architecture; only the weights differ.

    python3 tools/reference_dimer.py --weights W.safetensors [--config-json CFG.json] \
        --images X.npy --cameras C.npy --points P.npy --out OUT.npz \
        [--stage encoder|triplane|all] [--intermediates] [--tokens-in T.npy] [--planes-in PL.npy]

Inputs: images [K, H, W, 3] in [0, 1] (H = W = input_res), cameras [K, 16] (§4.1 embedding),
points [M, 3] in the triplane frame. The config comes from the file's `dimer_config` metadata
unless --config-json is given. Outputs (float64) in OUT.npz:
    tokens    [K*T, D]  encoder output (final LayerNorm applied; view-major, CLS first per view)
    planes    [3, C, 2R, 2R]  triplanes (xy, xz, zy)
    sdf       [M]       net_sdf raw output
    rgb       [M, 3]    sigmoid(net_rgb) * 1.002 - 0.001
    material  [M, 2]    sigmoid(net_material); channel 1 (roughness) then r*(1-0.0016)+0.0016
    material_raw [M, 2] net_material before any transform
--stage encoder stops after `tokens`, --stage triplane after `planes`. --tokens-in starts at the
triplane transformer from given tokens [K*T, D]; --planes-in starts at the heads from given planes.
--intermediates adds: pos_embed_resized [P*P, D] (patch part, bicubic "+0.1" resize),
camera_embed [K, D], embeddings [K*T, D] (patch+CLS+pos, before layer 0), enc_layer_{i} [K*T, D]
(after encoder layer i, before the final LN), enc_mod_{i} [K, 4D] (adaLN output),
tf_layer_{j} [3R^2, Dt] (after triplane block j), tf_out [3R^2, Dt] (after the final norm),
features [M, 3C] (concatenated triplane samples).
"""
import argparse
import json
import math
import sys

import numpy as np

PREFIX = "lrm_generator."
CUBIC_A = -0.75

try:
    from scipy.special import erf as _erf
except ImportError:  # exact but slower
    _erf = np.vectorize(math.erf, otypes=[np.float64])


# ----------------------------------------------------------------------------- weights

def load_weights(path):
    """({name: float64 array}, config dict or None). Strips the `lrm_generator.` prefix."""
    from safetensors import safe_open
    tensors = {}
    with safe_open(path, framework="np") as f:
        meta = f.metadata() or {}
        names = list(f.keys())
        for k in names:
            try:
                tensors[k] = f.get_tensor(k)
            except Exception:  # bf16 has no numpy dtype: read the raw bits
                tensors[k] = _read_raw(path, k)
    prefixed = any(k.startswith(PREFIX) for k in tensors)
    out = {}
    for k, v in tensors.items():
        if prefixed:
            if not k.startswith(PREFIX):
                continue
            k = k[len(PREFIX):]
        out[k] = np.asarray(v, dtype=np.float64)
    cfg = json.loads(meta["dimer_config"]) if "dimer_config" in meta else None
    return out, cfg


def _read_raw(path, name):
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(n))
        info = header[name]
        s, e = info["data_offsets"]
        f.seek(8 + n + s)
        raw = f.read(e - s)
    if info["dtype"] != "BF16":
        raise ValueError(f"{path}: `{name}` has unsupported dtype {info['dtype']}")
    bits = np.frombuffer(raw, dtype="<u2").astype(np.uint32) << 16
    return bits.view(np.float32).reshape(info["shape"])


# ----------------------------------------------------------------------------- primitives

def layer_norm(x, w, b, eps):
    mu = x.mean(axis=-1, keepdims=True)
    var = ((x - mu) ** 2).mean(axis=-1, keepdims=True)  # biased, as torch
    return (x - mu) / np.sqrt(var + eps) * w + b


def gelu(x):
    return 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0)))


def silu(x):
    return x / (1.0 + np.exp(-x))


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def linear(x, w, b=None):
    y = x @ w.T
    return y if b is None else y + b


def attention(q, k, v, heads, max_scores=1 << 24):
    """softmax(Q K^T / sqrt(hd)) V per head; q [Lq, D], k, v [Lk, D] -> [Lq, D]. Queries are
    processed in chunks so the score matrix stays under `max_scores` entries (official cross-
    attention is 16 x 3072 x 4100)."""
    lq, dim = q.shape
    hd = dim // heads
    kh = k.reshape(-1, heads, hd).transpose(1, 0, 2)
    vh = v.reshape(-1, heads, hd).transpose(1, 0, 2)
    out = np.empty((lq, dim))
    step = max(1, max_scores // (heads * kh.shape[1]))
    for a in range(0, lq, step):
        qh = q[a:a + step].reshape(-1, heads, hd).transpose(1, 0, 2)
        s = qh @ kh.transpose(0, 2, 1) / math.sqrt(hd)
        s = s - s.max(axis=-1, keepdims=True)
        p = np.exp(s)
        p /= p.sum(axis=-1, keepdims=True)
        out[a:a + step] = (p @ vh).transpose(1, 0, 2).reshape(-1, dim)
    return out


def cubic_coeffs(t, a=CUBIC_A):
    """PyTorch's 4 bicubic tap weights for fractional offset t (taps at -1, 0, 1, 2)."""
    def c1(x):  # |x| <= 1
        return ((a + 2) * x - (a + 3)) * x * x + 1
    def c2(x):  # 1 < |x| < 2
        return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a
    return np.array([c2(t + 1), c1(t), c1(1 - t), c2(2 - t)])


def bicubic_matrix(n_in, n_out, scale_factor):
    """[n_out, n_in] matrix of F.interpolate(mode='bicubic', align_corners=False,
    scale_factor=s) along one axis: src = (dst + 0.5) / s - 0.5, taps clamped to the border."""
    m = np.zeros((n_out, n_in))
    for dst in range(n_out):
        src = (dst + 0.5) / scale_factor - 0.5
        i0 = math.floor(src)
        w = cubic_coeffs(src - i0)
        for tap in range(4):
            m[dst, min(max(i0 - 1 + tap, 0), n_in - 1)] += w[tap]
    return m


def resize_pos_embed(pos, pos_grid, p):
    """DINO "+0.1" interpolation of the patch position embeddings [g*g, D] -> [p*p, D].
    scale_factor = (p + 0.1) / g, so src = (dst + 0.5) * g / (p + 0.1) - 0.5 (§2.1). When the
    patch count already matches, the embeddings are used as they are (as HF/DINO do)."""
    if p == pos_grid:
        return pos.copy()
    s = (p + 0.1) / pos_grid
    n_out = math.floor(pos_grid * s)
    assert n_out == p, (n_out, p)
    m = bicubic_matrix(pos_grid, p, s)
    grid = pos.reshape(pos_grid, pos_grid, -1)  # [row, col, D]
    out = np.einsum("yi,ijd,xj->yxd", m, grid, m)
    return out.reshape(p * p, -1)


def grid_sample(plane, gx, gy):
    """F.grid_sample(bilinear, zeros padding, align_corners=False) of plane [C, H, W] at
    normalised coords gx (width) and gy (height), each [M]; returns [M, C]."""
    c, h, w = plane.shape
    px = ((gx + 1) * w - 1) / 2
    py = ((gy + 1) * h - 1) / 2
    x0 = np.floor(px).astype(np.int64)
    y0 = np.floor(py).astype(np.int64)
    fx, fy = px - x0, py - y0
    out = np.zeros((len(gx), c))
    for dx, wx in ((0, 1 - fx), (1, fx)):
        for dy, wy in ((0, 1 - fy), (1, fy)):
            xi, yi = x0 + dx, y0 + dy
            ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
            vals = plane[:, np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)].T  # [M, C]
            out += vals * (wx * wy * ok)[:, None]
    return out


def conv_transpose_2x2(x, w, b):
    """ConvTranspose2d(k=2, s=2, p=0): x [Cin, R, R], w [Cin, Cout, 2, 2] -> [Cout, 2R, 2R],
    out[o, 2i+a, 2j+b] = bias[o] + sum_c x[c, i, j] w[c, o, a, b]."""
    cin, r, r2 = x.shape
    cout = w.shape[1]
    y = np.einsum("cij,coab->oiajb", x, w).reshape(cout, 2 * r, 2 * r2)
    return y + b[:, None, None]


def patch_embed(x, w, b, patch):
    """Conv2d(3, D, k=patch, s=patch) as reshape + matmul: x [K, 3, H, W] -> [K, P*P, D]
    (token order row-major over the patch grid)."""
    k, cin, h, wd = x.shape
    ph, pw = h // patch, wd // patch
    cols = x.reshape(k, cin, ph, patch, pw, patch).transpose(0, 2, 4, 1, 3, 5).reshape(k, ph * pw, cin * patch * patch)
    return cols @ w.reshape(w.shape[0], -1).T + b


# ----------------------------------------------------------------------------- network

def encoder(W, c, images, cameras, rec):
    """ViT-B/16-style encoder with adaLN camera modulation (§2.1). Returns [K*T, D]."""
    k, h, wd, ch = images.shape
    if h != c["input_res"] or wd != c["input_res"] or ch != 3:
        raise ValueError(f"images must be [K, {c['input_res']}, {c['input_res']}, 3], got {list(images.shape)}")
    if cameras.shape != (k, c["camera_dim"]):
        raise ValueError(f"cameras must be [{k}, {c['camera_dim']}], got {list(cameras.shape)}")
    d, eps, heads, p = c["enc_dim"], c["enc_eps"], c["enc_heads"], c["input_res"] // c["patch"]
    e = "encoder.model"
    x = (2.0 * images - 1.0).transpose(0, 3, 1, 2)  # DINO mean = std = 0.5
    tok = patch_embed(x, W[f"{e}.embeddings.patch_embeddings.projection.weight"],
                      W[f"{e}.embeddings.patch_embeddings.projection.bias"], c["patch"])
    cls = np.broadcast_to(W[f"{e}.embeddings.cls_token"].reshape(1, 1, d), (k, 1, d))
    tok = np.concatenate([cls, tok], axis=1)
    pos = W[f"{e}.embeddings.position_embeddings"].reshape(-1, d)
    pos_patch = resize_pos_embed(pos[1:], c["pos_grid"], p)
    tok = tok + np.concatenate([pos[:1], pos_patch], axis=0)[None]
    rec["pos_embed_resized"] = pos_patch
    rec["embeddings"] = tok.reshape(-1, d)
    cam = linear(silu(linear(cameras, W["encoder.camera_embedder.0.weight"], W["encoder.camera_embedder.0.bias"])),
                 W["encoder.camera_embedder.2.weight"], W["encoder.camera_embedder.2.bias"])
    rec["camera_embed"] = cam
    for i in range(c["enc_layers"]):
        l = f"{e}.encoder.layer.{i}"
        mod = linear(silu(cam), W[f"{l}.adaLN_modulation.1.weight"], W[f"{l}.adaLN_modulation.1.bias"])
        rec[f"enc_mod_{i}"] = mod
        shift_msa, scale_msa, shift_mlp, scale_mlp = np.split(mod, 4, axis=1)
        out = np.empty_like(tok)
        for v in range(k):
            xv = tok[v]
            hh = layer_norm(xv, W[f"{l}.layernorm_before.weight"], W[f"{l}.layernorm_before.bias"], eps)
            hh = hh * (1 + scale_msa[v]) + shift_msa[v]
            q = linear(hh, W[f"{l}.attention.attention.query.weight"], W[f"{l}.attention.attention.query.bias"])
            kk = linear(hh, W[f"{l}.attention.attention.key.weight"], W[f"{l}.attention.attention.key.bias"])
            vv = linear(hh, W[f"{l}.attention.attention.value.weight"], W[f"{l}.attention.attention.value.bias"])
            a = linear(attention(q, kk, vv, heads), W[f"{l}.attention.output.dense.weight"], W[f"{l}.attention.output.dense.bias"])
            xv = xv + a
            hh = layer_norm(xv, W[f"{l}.layernorm_after.weight"], W[f"{l}.layernorm_after.bias"], eps)
            hh = hh * (1 + scale_mlp[v]) + shift_mlp[v]
            m = linear(gelu(linear(hh, W[f"{l}.intermediate.dense.weight"], W[f"{l}.intermediate.dense.bias"])),
                       W[f"{l}.output.dense.weight"], W[f"{l}.output.dense.bias"])
            out[v] = xv + m
        tok = out
        rec[f"enc_layer_{i}"] = tok.reshape(-1, d)
    tok = layer_norm(tok, W[f"{e}.layernorm.weight"], W[f"{e}.layernorm.bias"], eps)
    return tok.reshape(-1, d)


def triplane(W, c, cond, rec):
    """Triplane transformer + ConvTranspose (§2.2). cond [K*T, D] -> planes [3, C, 2R, 2R]."""
    t, heads, r = c["tf_dim"], c["tf_heads"], c["triplane_low_res"]
    if cond.ndim != 2 or cond.shape[1] != c["enc_dim"]:
        raise ValueError(f"tokens must be [N, {c['enc_dim']}], got {list(cond.shape)}")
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
        q, k, v = qkv[:, :t], qkv[:, t:2 * t], qkv[:, 2 * t:]
        x = x + attention(q, k, v, heads) @ W[f"{l}.self_attn.out_proj.weight"].T
        h = layer_norm(x, W[f"{l}.norm3.weight"], W[f"{l}.norm3.bias"], 1e-5)
        x = x + linear(gelu(linear(h, W[f"{l}.mlp.0.weight"], W[f"{l}.mlp.0.bias"])), W[f"{l}.mlp.3.weight"], W[f"{l}.mlp.3.bias"])
        rec[f"tf_layer_{j}"] = x
    x = layer_norm(x, W["transformer.norm.weight"], W["transformer.norm.bias"], 1e-6)
    rec["tf_out"] = x
    grid = x.reshape(3, r, r, t)  # token = plane*R^2 + row*R + col
    return np.stack([conv_transpose_2x2(grid[i].transpose(2, 0, 1), W["transformer.deconv.weight"],
                                        W["transformer.deconv.bias"]) for i in range(3)])


def sample_triplane(planes, pts):
    """Concatenated features [M, 3C] from planes xy, xz, zy (§2.3; box_warp 2 -> scale 1)."""
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    return np.concatenate([grid_sample(planes[0], x, y), grid_sample(planes[1], x, z),
                           grid_sample(planes[2], z, y)], axis=1)


def head(W, name, f):
    p = f"synthesizer.decoder.{name}"
    h = np.maximum(linear(f, W[f"{p}.0.weight"], W[f"{p}.0.bias"]), 0)
    h = np.maximum(linear(h, W[f"{p}.2.weight"], W[f"{p}.2.bias"]), 0)
    h = np.maximum(linear(h, W[f"{p}.4.weight"], W[f"{p}.4.bias"]), 0)
    return linear(h, W[f"{p}.6.weight"], W[f"{p}.6.bias"])


def heads(W, planes, pts, rec):
    f = sample_triplane(planes, pts)
    rec["features"] = f
    sdf = head(W, "net_sdf", f)[:, 0]
    rgb = sigmoid(head(W, "net_rgb", f)) * 1.002 - 0.001
    mat_raw = head(W, "net_material", f)
    mat = sigmoid(mat_raw)
    mat[:, 1] = mat[:, 1] * (1 - 0.0016) + 0.0016
    return sdf, rgb, mat, mat_raw


def run(W, c, images=None, cameras=None, points=None, stage="all", tokens=None, planes=None):
    """Everything computed, as a dict of arrays (intermediates included)."""
    rec = {}
    if planes is None:
        if tokens is None:
            tokens = encoder(W, c, images, cameras, rec)
        rec["tokens"] = tokens
        if stage == "encoder":
            return rec
        planes = triplane(W, c, tokens, rec)
    rec["planes"] = planes
    if stage == "triplane":
        return rec
    rec["sdf"], rec["rgb"], rec["material"], rec["material_raw"] = heads(W, planes, points, rec)
    return rec


FINAL = ("tokens", "planes", "sdf", "rgb", "material", "material_raw")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--config-json")
    ap.add_argument("--images")
    ap.add_argument("--cameras")
    ap.add_argument("--points")
    ap.add_argument("--tokens-in")
    ap.add_argument("--planes-in")
    ap.add_argument("--stage", choices=("encoder", "triplane", "all"), default="all")
    ap.add_argument("--intermediates", action="store_true")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    try:
        W, cfg = load_weights(a.weights)
    except Exception as e:
        print(f"{a.weights}: cannot load weights: {e}", file=sys.stderr)
        return 1
    if a.config_json:
        with open(a.config_json) as f:
            cfg = json.load(f)
    if cfg is None:
        print(f"{a.weights}: no `dimer_config` metadata: pass --config-json", file=sys.stderr)
        return 1
    load = lambda p: None if p is None else np.load(p).astype(np.float64)
    images, cameras, points = load(a.images), load(a.cameras), load(a.points)
    tokens, planes = load(a.tokens_in), load(a.planes_in)
    if planes is None and tokens is None and (images is None or cameras is None):
        print("--images and --cameras are required (or --tokens-in / --planes-in)", file=sys.stderr)
        return 1
    if a.stage == "all" and points is None:
        print("--points is required for --stage all", file=sys.stderr)
        return 1
    try:
        rec = run(W, cfg, images, cameras, points, a.stage, tokens, planes)
    except (KeyError, ValueError) as e:
        print(f"reference_dimer: {e}", file=sys.stderr)
        return 1
    out = rec if a.intermediates else {k: v for k, v in rec.items() if k in FINAL}
    np.savez(a.out, **out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
