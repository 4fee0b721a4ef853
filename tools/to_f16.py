#!/usr/bin/env python3
"""Stores a dimer safetensors file in float16 (the metadata, with `dimer_config`, is kept):
python3 tools/to_f16.py IN.safetensors OUT.safetensors. Values beyond f16's range are an error."""
import sys

import numpy as np
from safetensors import safe_open
from safetensors.numpy import save_file

src, dst = sys.argv[1], sys.argv[2]
with safe_open(src, framework="np") as f:
    meta = f.metadata() or {}
    out = {}
    for k in f.keys():
        v = f.get_tensor(k)
        h = v.astype(np.float16)
        if not np.all(np.isfinite(h[np.isfinite(v)])):
            sys.exit(f"{src}: `{k}` overflows float16")
        out[k] = h
save_file(out, dst, metadata=meta)
print(f"wrote {dst}: {len(out)} tensors as float16")
