#!/usr/bin/env python3
"""numpy `a @ b` GFLOP/s on f32 square matrices, for comparison with benches/gemm.rs.

Usage: python3 tools/bench_numpy.py 1024 2048
Prints one line `numpy N GFLOPS` per size (min time of a few runs after a warm-up), preceded
by a `blas:` line naming the BLAS numpy uses.
"""
import sys
import time

try:
    import numpy as np
except ImportError:
    print("numpy: not installed")
    sys.exit(2)


def blas_name():
    try:
        from threadpoolctl import threadpool_info

        for lib in threadpool_info():
            if lib.get("user_api") == "blas":
                return f"{lib.get('internal_api')} {lib.get('version')} ({lib.get('architecture')}, {lib.get('num_threads')} threads)"
    except ImportError:
        pass
    try:
        cfg = np.show_config(mode="dicts")
        blas = cfg.get("Build Dependencies", {}).get("blas", {})
        return f"{blas.get('name')} {blas.get('version')} ({blas.get('openblas configuration', '').strip()})"
    except Exception as e:  # older numpy
        return f"unknown ({e})"


def main():
    sizes = [int(s) for s in sys.argv[1:]] or [1024, 2048]
    print(f"blas: numpy {np.__version__}, {blas_name()}")
    rng = np.random.default_rng(0)
    for n in sizes:
        a = rng.standard_normal((n, n), dtype=np.float32)
        b = rng.standard_normal((n, n), dtype=np.float32)
        a @ b  # warm-up
        reps = 5 if n <= 1024 else 3
        best = float("inf")
        for _ in range(reps):
            t = time.perf_counter()
            a @ b
            best = min(best, time.perf_counter() - t)
        print(f"numpy {n} {2.0 * n**3 / best / 1e9:.2f}")


if __name__ == "__main__":
    main()
