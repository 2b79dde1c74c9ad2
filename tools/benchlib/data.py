"""Input-pipeline benchmark: training batches per second that `TrainLoader` delivers at 256x320,
batch 4, 3 frames per sample (target + 2 references), pseudo depth, augmentation on, for several
worker counts. The data is a small synthetic dataset rendered at 256x320 into a temporary folder
(rendering is not timed).

Used by the `tools/bench.py` dispatcher: `run(args)` returns a list of row dicts. `args` may carry
`quick` (bool: fewer batches, for checking that the code runs) and `workers` (list of worker
counts); anything missing takes the defaults below.
"""

from __future__ import annotations

import pathlib
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

HEIGHT, WIDTH, BATCH, NUM_REFS = 256, 320, 4, 2


def _measure(root: pathlib.Path, workers: int, n_batches: int, warmup: int) -> tuple[float, float]:
    """(batches per second after warm-up, seconds to the first batch)."""
    from borejax.data.pipeline import TrainLoader

    loader = TrainLoader(root, height=HEIGHT, width=WIDTH, batch_size=BATCH, seed=0, num_refs=NUM_REFS,
                         augment=True, num_workers=workers)
    start = time.perf_counter()
    it = loader.iterate(0)
    try:
        next(it)
        first = time.perf_counter() - start
        for _ in range(warmup):
            next(it)
        t0 = time.perf_counter()
        for _ in range(n_batches):
            next(it)
        elapsed = time.perf_counter() - t0
    finally:
        it.close()
    return n_batches / elapsed, first


def run(args) -> list[dict]:
    from borejax.data import synthetic

    quick = bool(getattr(args, "quick", False))
    workers = list(getattr(args, "workers", None) or ([0, 2] if quick else [0, 1, 2, 4]))
    n_batches, warmup = (5, 1) if quick else (100, 5)
    config = synthetic.SyntheticConfig(scenes=2 if quick else 4, val_scenes=0, test_scenes=0,
                                       frames=8 if quick else 24, height=HEIGHT, width=WIDTH, supersample=1, seed=0)
    rows = []
    with tempfile.TemporaryDirectory(prefix="borejax-bench-data-") as tmp:
        root = synthetic.generate(pathlib.Path(tmp) / "synthetic", config, progress=False)
        for w in workers:
            bps, first = _measure(root, w, n_batches, warmup)
            rows.append({
                "benchmark": "data.train_loader",
                "config": f"{HEIGHT}x{WIDTH} batch {BATCH} frames {1 + NUM_REFS} workers {w}",
                "value": round(bps, 2),
                "unit": "batches/s",
                "first_batch_s": round(first, 3),
                "batches": n_batches,
            })
    return rows


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(description="Time the training input pipeline (prints one row per worker count).")
    p.add_argument("--quick", action="store_true", help="few batches: only checks that the benchmark runs")
    p.add_argument("--workers", type=int, nargs="*", default=None, help="worker counts to time")
    for row in run(p.parse_args()):
        print(row)
