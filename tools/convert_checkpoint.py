#!/usr/bin/env python3
"""Convert an official DiMeR checkpoint to safetensors for dimer.

    python3 tools/convert_checkpoint.py DiMeR_geometry.ckpt geometry.safetensors
    python3 tools/convert_checkpoint.py DiMeR_texture.ckpt  texture.safetensors [--dtype f16]

The official files (HF model repo LutaoJiang/DiMeR, ../shared/design/dimer-architecture.md §7.1)
are `torch.save` zips whose top level is a flat dict of tensors named `lrm_generator.<key>`.
Reading them needs PyTorch, at conversion time only (`pip install torch`; dimer itself and its
tests never need it). The converter strips the prefix, drops every other tensor (e.g. `lpips.*`)
with a note, checks the 511 names and shapes of §7.2 (or those of `--config-json`), rejects
NaN/Inf and non-float dtypes, and writes a safetensors file whose metadata `dimer_config` holds
the model config as JSON (the `official` config by default), so `dimer` needs no `--config`.

Inputs may also be `.npz` or `.safetensors` (same names, prefixed or not): that is how the tests
exercise the renaming and validation without PyTorch. bf16 tensors become f32 (or f16 with
`--dtype f16`); `--dtype keep` (default) keeps f32/f16 as they are.
"""
import argparse
import json
import os
import sys

import numpy as np

PREFIX = "lrm_generator."
MODEL_ROOTS = ("encoder.", "transformer.", "synthesizer.")

# The `official` config exactly as dimer's Rust `Config::official()` serialises it (serde field names).
OFFICIAL = {
    "name": "official", "input_res": 512, "patch": 16, "pos_grid": 14,
    "enc_dim": 768, "enc_layers": 12, "enc_heads": 12, "enc_mlp": 3072, "enc_eps": 1e-12,
    "camera_dim": 16, "tf_dim": 1024, "tf_layers": 16, "tf_heads": 16, "tf_mlp": 4096,
    "triplane_low_res": 32, "triplane_dim": 80, "mlp_hidden": 64, "grid_res": 192, "grid_scale": 2.1,
}


def expected_keys(c):
    """Names and shapes of every parameter of the model (§7.2), for config dict `c`."""
    d, t = c["enc_dim"], c["tf_dim"]
    k = []
    e = "encoder.model"
    k.append((f"{e}.embeddings.cls_token", (1, 1, d)))
    k.append((f"{e}.embeddings.position_embeddings", (1, c["pos_grid"] ** 2 + 1, d)))
    k.append((f"{e}.embeddings.patch_embeddings.projection.weight", (d, 3, c["patch"], c["patch"])))
    k.append((f"{e}.embeddings.patch_embeddings.projection.bias", (d,)))
    for i in range(c["enc_layers"]):
        l = f"{e}.encoder.layer.{i}"
        for qkv in ("query", "key", "value"):
            k.append((f"{l}.attention.attention.{qkv}.weight", (d, d)))
            k.append((f"{l}.attention.attention.{qkv}.bias", (d,)))
        k.append((f"{l}.attention.output.dense.weight", (d, d)))
        k.append((f"{l}.attention.output.dense.bias", (d,)))
        k.append((f"{l}.intermediate.dense.weight", (c["enc_mlp"], d)))
        k.append((f"{l}.intermediate.dense.bias", (c["enc_mlp"],)))
        k.append((f"{l}.output.dense.weight", (d, c["enc_mlp"])))
        k.append((f"{l}.output.dense.bias", (d,)))
        for ln in ("layernorm_before", "layernorm_after"):
            k.append((f"{l}.{ln}.weight", (d,)))
            k.append((f"{l}.{ln}.bias", (d,)))
        k.append((f"{l}.adaLN_modulation.1.weight", (4 * d, d)))
        k.append((f"{l}.adaLN_modulation.1.bias", (4 * d,)))
    k.append((f"{e}.layernorm.weight", (d,)))
    k.append((f"{e}.layernorm.bias", (d,)))
    k.append(("encoder.camera_embedder.0.weight", (d, c["camera_dim"])))
    k.append(("encoder.camera_embedder.0.bias", (d,)))
    k.append(("encoder.camera_embedder.2.weight", (d, d)))
    k.append(("encoder.camera_embedder.2.bias", (d,)))
    k.append(("transformer.pos_embed", (1, 3 * c["triplane_low_res"] ** 2, t)))
    for j in range(c["tf_layers"]):
        l = f"transformer.layers.{j}"
        for n in ("norm1", "norm2", "norm3"):
            k.append((f"{l}.{n}.weight", (t,)))
            k.append((f"{l}.{n}.bias", (t,)))
        k.append((f"{l}.cross_attn.q_proj_weight", (t, t)))
        k.append((f"{l}.cross_attn.k_proj_weight", (t, d)))
        k.append((f"{l}.cross_attn.v_proj_weight", (t, d)))
        k.append((f"{l}.cross_attn.out_proj.weight", (t, t)))
        k.append((f"{l}.self_attn.in_proj_weight", (3 * t, t)))
        k.append((f"{l}.self_attn.out_proj.weight", (t, t)))
        k.append((f"{l}.mlp.0.weight", (c["tf_mlp"], t)))
        k.append((f"{l}.mlp.0.bias", (c["tf_mlp"],)))
        k.append((f"{l}.mlp.3.weight", (t, c["tf_mlp"])))
        k.append((f"{l}.mlp.3.bias", (t,)))
    k.append(("transformer.norm.weight", (t,)))
    k.append(("transformer.norm.bias", (t,)))
    k.append(("transformer.deconv.weight", (t, c["triplane_dim"], 2, 2)))
    k.append(("transformer.deconv.bias", (c["triplane_dim"],)))
    h = c["mlp_hidden"]
    for head, out in (("net_sdf", 1), ("net_rgb", 3), ("net_material", 2)):
        p = f"synthesizer.decoder.{head}"
        k += [(f"{p}.0.weight", (h, 3 * c["triplane_dim"])), (f"{p}.0.bias", (h,)),
              (f"{p}.2.weight", (h, h)), (f"{p}.2.bias", (h,)),
              (f"{p}.4.weight", (h, h)), (f"{p}.4.bias", (h,)),
              (f"{p}.6.weight", (out, h)), (f"{p}.6.bias", (out,))]
    return k


class ConvertError(Exception):
    pass


def read_input(path):
    """A flat {name: numpy array} dict; bf16 comes back as float32 (exact)."""
    ext = os.path.splitext(path)[1].lower()
    if ext == ".npz":
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    if ext == ".safetensors":
        try:
            from safetensors.numpy import load_file
        except ImportError:
            raise ConvertError("reading .safetensors needs the `safetensors` package (pip install safetensors)")
        return load_file(path)
    # Anything else is taken as a torch.save checkpoint (.ckpt, .pt, .pth, .bin).
    try:
        import torch
    except ImportError:
        raise ConvertError(
            f"{path}: reading a PyTorch checkpoint needs PyTorch, at conversion time only: "
            "pip install torch (CPU wheels are enough), then run this script again")
    obj = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
        obj = obj["state_dict"]  # tolerate a Lightning wrapper, though DiMeR's files are flat
    if not isinstance(obj, dict):
        raise ConvertError(f"{path}: top level is {type(obj).__name__}, expected a dict of tensors")
    out = {}
    for k, v in obj.items():
        if not torch.is_tensor(v):
            continue
        if v.dtype == torch.bfloat16:
            v = v.float()
        out[k] = v.detach().cpu().contiguous().numpy()
    return out


def convert(tensors, config, dtype="keep", log=print):
    """Renames, filters and checks; returns the model dict or raises ConvertError listing problems."""
    names = list(tensors)
    prefixed = any(n.startswith(PREFIX) for n in names)
    model, ignored, problems = {}, [], []
    for n in names:
        if prefixed:
            m = n[len(PREFIX):] if n.startswith(PREFIX) else None
        else:
            m = n if n.startswith(MODEL_ROOTS) else None
        if m is None:
            ignored.append(n)
            continue
        if m in model:
            problems.append(f"`{m}` appears twice")
            continue
        model[m] = tensors[n]
    if ignored:
        log(f"note: ignoring {len(ignored)} non-model tensors ({', '.join(ignored[:5])}{', ...' if len(ignored) > 5 else ''})")
    expected = expected_keys(config)
    for name, shape in expected:
        if name not in model:
            problems.append(f"missing `{name}` {list(shape)}")
        elif tuple(model[name].shape) != tuple(shape):
            problems.append(f"`{name}` has shape {list(model[name].shape)}, expected {list(shape)}")
    known = {n for n, _ in expected}
    problems += [f"unexpected `{n}`" for n in sorted(model) if n not in known]
    out = {}
    for name in sorted(model):
        a = model[name]
        if a.dtype not in (np.float32, np.float16):
            problems.append(f"`{name}` has dtype {a.dtype}; DiMeR weights must be float32, float16 or bfloat16")
            continue
        if dtype == "f32":
            a = a.astype(np.float32)
        elif dtype == "f16":
            b = a.astype(np.float16)
            if np.isfinite(a).all() and not np.isfinite(b).all():
                problems.append(f"`{name}` overflows float16")
            a = b
        bad = ~np.isfinite(a)
        if bad.any():
            problems.append(f"`{name}`: {int(np.isnan(a).sum())} NaN, {int(np.isinf(a).sum())} Inf")
        out[name] = np.ascontiguousarray(a)
    if problems:
        raise ConvertError(f"weights do not match the `{config['name']}` config ({len(problems)} problems):\n  "
                           + "\n  ".join(problems))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("input", help="DiMeR_geometry.ckpt / DiMeR_texture.ckpt (torch), or .npz / .safetensors")
    ap.add_argument("output", help="output .safetensors")
    ap.add_argument("--config-json", help="model config JSON (default: the official config)")
    ap.add_argument("--dtype", choices=("keep", "f32", "f16"), default="keep")
    a = ap.parse_args(argv)
    config = OFFICIAL
    if a.config_json:
        with open(a.config_json) as f:
            config = json.load(f)
    try:
        from safetensors.numpy import save_file
    except ImportError:
        print("convert_checkpoint: writing safetensors needs the `safetensors` package (pip install safetensors)", file=sys.stderr)
        return 2
    try:
        tensors = read_input(a.input)
        out = convert(tensors, config, a.dtype, log=lambda m: print(f"{a.input}: {m}", file=sys.stderr))
    except ConvertError as e:
        msg = str(e)
        print(msg if msg.startswith(a.input) else f"{a.input}: {msg}", file=sys.stderr)
        return 1
    except (OSError, ValueError) as e:
        print(f"{a.input}: cannot read: {e}", file=sys.stderr)
        return 1
    tmp = a.output + ".tmp"
    save_file(out, tmp, metadata={"dimer_config": json.dumps(config), "format": "pt"})
    os.replace(tmp, a.output)
    n = sum(int(np.prod(v.shape)) for v in out.values())
    print(f"wrote {a.output}: {len(out)} tensors, {n} parameters, config `{config['name']}`")
    return 0


if __name__ == "__main__":
    sys.exit(main())
