#!/usr/bin/env python3
"""numpy reference of dimer's split-sum PBR (src/render/pbr, docs/pbr.md), written from the
spec, not from the shaders: equirect -> cube (texel centres, bilinear, wrap u / clamp v), 2x2
box mips, GGX prefilter by brute force over *every* texel of a level with the N.L >= cos_cut
test (no culling), exact-solid-angle irradiance, seam-aware bilinear cube lookups, mip
interpolation, the BRDF table rows it needs, and the light maps / shaded image in f64.

Usage: python3 tools/pbr_ref.py DIR [--bench]
DIR holds params.json and raw little-endian f32 files (equirect.f32 [h, w, 3]; normals.f32,
positions.f32 [H, W, 3]; mask.f32 [H, W]); the script writes spec_K.f32, diffuse.f32 and
out.f32 ([H, W, 6 or 9]) there. --bench prints the seconds of the env preprocessing.
"""
import json
import os
import sys
import time

import numpy as np

# Face frames: face f holds A + u U + v V (OpenGL order, nvdiffrec cube_to_dir).
A = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
U = np.array([[0, 0, -1], [0, 0, 1], [1, 0, 0], [1, 0, 0], [1, 0, 0], [-1, 0, 0]], float)
V = np.array([[0, -1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [0, -1, 0], [0, -1, 0]], float)


def texel_dirs(n):
    """[6, n, n, 3] unnormalised texel-centre directions (row j, column i)."""
    c = (np.arange(n) + 0.5) * 2.0 / n - 1.0
    v, u = np.meshgrid(c, c, indexing="ij")
    return A[:, None, None, :] + u[None, :, :, None] * U[:, None, None, :] + v[None, :, :, None] * V[:, None, None, :]


def normalize(d):
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def latlong_to_cube(img, n):
    h, w, _ = img.shape
    d = normalize(texel_dirs(n))
    tu = np.where(np.abs(d[..., 0]) + np.abs(d[..., 2]) > 0, np.arctan2(d[..., 0], -d[..., 2]) / (2 * np.pi) + 0.5, 0.5)
    tv = np.arccos(np.clip(d[..., 1], -1, 1)) / np.pi
    x, y = tu * w - 0.5, tv * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    xl, xr = x0.astype(int) % w, (x0.astype(int) + 1) % w
    yt, yb = np.clip(y0.astype(int), 0, h - 1), np.clip(y0.astype(int) + 1, 0, h - 1)
    return (1 - fy) * ((1 - fx) * img[yt, xl] + fx * img[yt, xr]) + fy * ((1 - fx) * img[yb, xl] + fx * img[yb, xr])


def box_mip(c):
    return 0.25 * (c[:, 0::2, 0::2] + c[:, 1::2, 0::2] + c[:, 0::2, 1::2] + c[:, 1::2, 1::2])


def cone_cut(r, cutoff):
    a2 = r ** 4
    th = np.linspace(0, np.pi / 2, 1000000)
    c = np.clip(np.cos(th), 0, 1)
    d = (c * a2 - c) * c + 1
    cum = np.cumsum(a2 / (d * d * np.pi))
    return np.cos(th[np.argmax(cum >= cum[-1] * cutoff)])


def prefilter(c, r, cc, n_out):
    """Level of side n_out filtered with roughness r and cone cut cc over the texels of box
    level c (the output's own or a coarser one)."""
    n = c.shape[1]
    a2 = r ** 4
    L = texel_dirs(n).reshape(-1, 3)
    il = 1 / np.linalg.norm(L, axis=1)
    L = L * il[:, None]
    col = c.reshape(-1, 3)
    N = normalize(texel_dirs(n_out)).reshape(-1, 3)
    out = np.zeros_like(N)
    for s in range(0, len(N), 512):
        nl = N[s : s + 512] @ L.T
        nh2 = 0.5 + 0.5 * np.minimum(nl, 1)
        d = 1 - nh2 * (1 - a2)
        w = np.where(nl >= cc, nl * a2 / (d * d) * il[None, :] ** 3, 0)
        out[s : s + 512] = (w @ col) / w.sum(1, keepdims=True)
    return out.reshape(6, n_out, n_out, 3)


def irradiance(c):
    m = c.shape[1]
    e = np.arange(m + 1) * 2.0 / m - 1.0
    F = lambda u, v: np.arctan2(u * v, np.sqrt(u * u + v * v + 1))
    v0, u0 = np.meshgrid(e[:-1], e[:-1], indexing="ij")
    v1, u1 = np.meshgrid(e[1:], e[1:], indexing="ij")
    om = F(u1, v1) - F(u0, v1) - F(u1, v0) + F(u0, v0)
    L = normalize(texel_dirs(m)).reshape(-1, 3)
    w = np.clip(L @ L.T, 0, 0.999) * np.tile(om.reshape(-1), 6)[None, :]
    return ((w @ c.reshape(-1, 3)) / np.pi).reshape(c.shape)


def cube_texel(c, f, i, j):
    """Texel values at (face f, column i, row j); a tap one texel outside the face (on one
    axis) is the neighbouring face's texel holding the extended centre direction, a corner tap
    (outside on both axes) the mean of the taps at (clip(i), clip(j)), (i, clip(j)) and
    (clip(i), j)."""
    n = c.shape[1]
    corner = ((i < 0) | (i >= n)) & ((j < 0) | (j >= n))
    if corner.any():
        out = np.empty(f.shape + (3,))
        k = ~corner
        out[k] = cube_texel(c, f[k], i[k], j[k])
        fc, ic, jc = f[corner], i[corner], j[corner]
        ci, cj = np.clip(ic, 0, n - 1), np.clip(jc, 0, n - 1)
        out[corner] = (c[fc, cj, ci] + cube_texel(c, fc, ic, cj) + cube_texel(c, fc, ci, jc)) / 3
        return out
    out_ = (i < 0) | (j < 0) | (i >= n) | (j >= n)
    ff, ii, jj = f.copy(), i.copy(), j.copy()
    if out_.any():
        u = 2 * (i[out_] + 0.5) / n - 1
        v = 2 * (j[out_] + 0.5) / n - 1
        d = A[f[out_]] + u[:, None] * U[f[out_]] + v[:, None] * V[f[out_]]
        g = face_of(d)
        w = np.sum(d * A[g], 1)
        uu, vv = np.sum(d * U[g], 1) / w, np.sum(d * V[g], 1) / w
        ff[out_] = g
        ii[out_] = np.clip(np.floor((uu + 1) * 0.5 * n).astype(int), 0, n - 1)
        jj[out_] = np.clip(np.floor((vv + 1) * 0.5 * n).astype(int), 0, n - 1)
    return c[ff, jj, ii]


def face_of(d):
    a = np.abs(d)
    fx = (a[:, 0] >= a[:, 1]) & (a[:, 0] >= a[:, 2])
    fy = ~fx & (a[:, 1] >= a[:, 2])
    return np.where(fx, np.where(d[:, 0] >= 0, 0, 1), np.where(fy, np.where(d[:, 1] >= 0, 2, 3), np.where(d[:, 2] >= 0, 4, 5)))


def cube_lookup(c, d):
    n = c.shape[1]
    f = face_of(d)
    w = np.sum(d * A[f], 1)
    u, v = np.sum(d * U[f], 1) / w, np.sum(d * V[f], 1) / w
    x, y = (u + 1) * 0.5 * n - 0.5, (v + 1) * 0.5 * n - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    tx, ty = (x - x0)[:, None], (y - y0)[:, None]
    i0, j0 = x0.astype(int), y0.astype(int)
    t = lambda di, dj: cube_texel(c, f, i0 + di, j0 + dj)
    return (1 - ty) * ((1 - tx) * t(0, 0) + tx * t(1, 0)) + ty * ((1 - tx) * t(0, 1) + tx * t(1, 1))


def radical_inverse(k):
    k = k.astype(np.uint64)
    r = np.zeros_like(k)
    for b in range(32):
        r |= ((k >> np.uint64(b)) & np.uint64(1)) << np.uint64(31 - b)
    return r.astype(float) / 2.0 ** 32


def lut_row(row, samples, size=256):
    """Row `row` (roughness (row + 0.5)/size) of the BRDF table: [size, 2]."""
    nov = (np.arange(size) + 0.5) / size
    r = (row + 0.5) / size
    a2 = r ** 4
    k = np.arange(samples)
    e1, e2 = (k + 0.5) / samples, radical_inverse(k)
    phi = 2 * np.pi * e1
    ct = np.sqrt((1 - e2) / (1 + (a2 - 1) * e2))
    st = np.sqrt(np.maximum(1 - ct * ct, 0))
    H = np.stack([st * np.cos(phi), st * np.sin(phi), ct], 1)
    Vv = np.stack([np.sqrt(1 - nov ** 2), np.zeros(size), nov], 1)
    voh = Vv @ H.T
    L_z = 2 * voh * H[None, :, 2] - nov[:, None]
    nol, noh = L_z, ct[None, :]
    ok = (nol > 0) & (voh > 0)
    nol_s = np.where(ok, nol, 1)
    vis = 0.5 / (nol_s * np.sqrt(nov[:, None] ** 2 * (1 - a2) + a2) + nov[:, None] * np.sqrt(nol_s ** 2 * (1 - a2) + a2))
    gv = np.where(ok, vis * 4 * nol_s * voh / noh, 0)
    fc = (1 - np.clip(voh, 0, 1)) ** 5
    return np.stack([((1 - fc) * gv).mean(1), (fc * gv).mean(1)], 1)


def lut_lookup(nov, r, samples, size=256):
    x = np.clip(nov * size - 0.5, 0, size - 1)
    y = min(max(r * size - 0.5, 0), size - 1)
    x0 = np.minimum(np.floor(x), size - 2).astype(int)
    y0 = int(min(np.floor(y), size - 2))
    tx, ty = (x - x0)[:, None], y - y0
    r0, r1 = lut_row(y0, samples), lut_row(y0 + 1, samples)
    a = (1 - tx) * r0[x0] + tx * r0[x0 + 1]
    b = (1 - tx) * r1[x0] + tx * r1[x0 + 1]
    return (1 - ty) * a + ty * b


def srgb(f):
    return np.clip(np.where(f <= 0.0031308, f * 12.92, 1.055 * np.maximum(f, 0.0031308) ** (1 / 2.4) - 0.055), 0, 1)


def build_env(img, res, min_res, cutoff, budget):
    sizes = [res]
    while sizes[-1] > min_res:
        sizes.append(sizes[-1] // 2)
    L = len(sizes)
    rough = [0.04 + k / (L - 2) * 0.96 for k in range(L - 1)] + [1.0]
    base = [latlong_to_cube(img, res)]
    for _ in sizes[1:]:
        base.append(box_mip(base[-1]))
    spec = []
    for k, r in enumerate(rough):
        cc = cone_cut(r, cutoff)
        s = k  # the source box level: the first within the texel budget
        while s + 1 < L and 3 * sizes[s] ** 2 * (1 - cc) > budget:
            s += 1
        spec.append(prefilter(base[s], r, cc, sizes[k]))
    return spec, irradiance(base[-1]), rough


def main():
    d = sys.argv[1]
    p = json.load(open(os.path.join(d, "params.json")))
    rd = lambda name, shape: np.fromfile(os.path.join(d, name), "<f4").astype(float).reshape(shape)
    img = rd("equirect.f32", (p["eq_h"], p["eq_w"], 3))
    t0 = time.perf_counter()
    spec, diff, rough = build_env(img, p["res"], p["min_res"], p["cutoff"], p["max_cone_texels"])
    if "--bench" in sys.argv:
        print(f"numpy envmap {p['res']}: {time.perf_counter() - t0:.3f} s")
    for k, s in enumerate(spec):
        s.astype("<f4").tofile(os.path.join(d, f"spec_{k}.f32"))
    diff.astype("<f4").tofile(os.path.join(d, "diffuse.f32"))
    if "H" not in p:
        return
    H, W = p["H"], p["W"]
    n = rd("normals.f32", (H * W, 3))
    x = rd("positions.f32", (H * W, 3))
    m = rd("mask.f32", (H * W,))
    cam = np.array(p["campos"])
    r = p["roughness"]
    q = cam[None, :] - x
    wo = normalize(q)
    nh = normalize(n)
    s = np.where(np.sum(nh * wo, 1) > 0, 1.0, -1.0)[:, None]
    ns = s * nh
    von = np.sum(wo * ns, 1)
    R = 2 * von[:, None] * ns - wo
    env = lambda v: v[:, [1, 2, 0]]  # triplane -> render frame
    Ls = len(spec)
    level = 0.0 if (p.get("prm_nan_mip") and r >= 1) else (min(max(r, 0.04), 1.0) - 0.04) / 0.96 * (Ls - 2)
    lo = min(int(np.floor(level)), Ls - 1)
    hi = min(lo + 1, Ls - 1)
    fr = 0.0 if hi == lo else level - lo
    dl = cube_lookup(diff, env(ns))
    sl = (1 - fr) * cube_lookup(spec[lo], env(R)) + (fr * cube_lookup(spec[hi], env(R)) if fr > 0 else 0)
    outs = [srgb(dl), srgb(sl)]
    if p.get("shaded"):
        met, kd = p["metallic"], np.array(p["kd"])
        fg = lut_lookup(np.maximum(von, 1e-4), r, p["lut_samples"])
        spec_col = 0.04 * (1 - met) + kd * met
        sh = sl * (spec_col[None, :] * fg[:, :1] + fg[:, 1:]) + dl * (kd * (1 - met))[None, :]
        outs.append(srgb(sh))
    out = np.concatenate(outs, 1)
    out[m <= 0] = p["background"]
    out.astype("<f4").tofile(os.path.join(d, "out.f32"))


if __name__ == "__main__":
    main()
