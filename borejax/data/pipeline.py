"""Training and evaluation input pipeline (numpy batches; never imports jax).

`TrainLoader` turns an SC-Depth layout into batches of (target, references, K, pseudo depth[,
labels]) at network resolution:

- `batch(step)` is a pure function of (seed, step): epoch = step // steps_per_epoch picks a
  seeded permutation of all samples, the step's slice of it is the global batch, and every sample's
  augmentation is drawn from a generator seeded by (seed, step, position in the global batch). So a
  run resumed at step s sees exactly the batches it would have seen, whatever the worker count.
- `iterate(start_step)` yields `batch(start_step)`, `batch(start_step + 1)`, ... computed ahead in
  `num_workers` spawned worker processes (spawn, not fork: the parent may already run JAX threads);
  `num_workers=0` computes them in-process. (Spawned workers re-import the caller's main module,
  so scripts must start iteration under `if __name__ == "__main__":`.)
- Multi-host: with `shard_count` processes, `batch_size` is the global batch; process
  `shard_index` receives rows [shard_index·b, (shard_index+1)·b) of it, b = batch_size / shard_count,
  so the processes' slices are disjoint and together form the global batch.

Batch dict (float32 unless noted): `tgt_img` (B,H,W,3) in [0,1], `ref_imgs` (B,R,H,W,3), `K`
(B,3,3) for the network-size pixels, `pseudo_depth` (B,H,W,1) (its own scale, 0 = invalid; absent
when `pseudo_dir=None`), `label` (B,H,W) int32 with 255 = ignore (only with `with_labels`).

`eval_batches(root, split, ...)` yields `{"img": (B,H,W,3), "depth": (B,Hgt,Wgt) metres (0 =
invalid), "name": [str]}` (+ `"edges"` (B,Hgt,Wgt) bool for iBims-1). The last batch may be
smaller, and a batch is cut early where the GT size changes (KITTI drives differ in size).
"""

from __future__ import annotations

import collections
import multiprocessing
import pathlib
from concurrent import futures
from concurrent.futures.process import BrokenProcessPool
from typing import Iterator

import numpy as np

from borejax.data import DataError
from borejax.data import folders, testsets, transforms
from borejax.data import io as dio
from borejax_deploy import prepare


class TrainLoader:
    """Deterministic, resumable, sharded training batches from `root/training/<split>.txt` scenes.

    With `num_workers` > 0, `iterate` loads batches in spawned worker processes; a worker that dies,
    or a batch not ready within `worker_timeout` seconds, raises a DataError naming the batch."""

    def __init__(self, root, *, height: int, width: int, batch_size: int, seed: int, frame_k: int = 1,
                 num_refs: int = 2, pseudo_dir: str | None = folders.PSEUDO_DIR, with_labels: bool = False,
                 augment: bool = True, num_workers: int = 2, shard_index: int = 0, shard_count: int = 1,
                 split: str = "train", label_dir: str = folders.LABEL_DIR, prefetch: int | None = None,
                 worker_timeout: float = 600.0):
        if batch_size < 1 or shard_count < 1 or batch_size % shard_count:
            raise DataError(f"batch_size ({batch_size}) must be a positive multiple of shard_count ({shard_count})")
        if not 0 <= shard_index < shard_count:
            raise DataError(f"shard_index must be in [0, {shard_count}), got {shard_index}")
        if height < 1 or width < 1:
            raise DataError(f"height/width must be positive, got {height}x{width}")
        self.root = pathlib.Path(root)
        self.height, self.width = int(height), int(width)
        self.batch_size, self.seed = int(batch_size), int(seed)
        self.frame_k, self.num_refs = int(frame_k), int(num_refs)
        self.pseudo_dir, self.with_labels, self.augment = pseudo_dir, bool(with_labels), bool(augment)
        self.num_workers = int(num_workers)
        self.shard_index, self.shard_count = int(shard_index), int(shard_count)
        self.local_batch_size = self.batch_size // self.shard_count
        self.prefetch = prefetch if prefetch is not None else max(2, 2 * self.num_workers)
        self.worker_timeout = float(worker_timeout)
        self.scenes = folders.training_scenes(self.root, split, frame_k=frame_k, num_refs=num_refs,
                                              pseudo_dir=pseudo_dir, label_dir=label_dir if with_labels else None)
        self.samples = folders.frame_samples(self.scenes, frame_k, num_refs)
        self.num_samples = len(self.samples)
        self.steps_per_epoch = self.num_samples // self.batch_size  # the incomplete last batch is dropped
        if self.steps_per_epoch == 0:
            raise DataError(f"{self.root / 'training' / (split + '.txt')}: {self.num_samples} samples, fewer than "
                            f"one batch of {self.batch_size}")
        classes = self.root / "classes.txt"
        self.num_classes = len(dio.read_list(classes)) if classes.is_file() else None

    def __repr__(self) -> str:
        return (f"TrainLoader({str(self.root)!r}, {len(self.scenes)} scenes, {self.num_samples} samples, "
                f"{self.steps_per_epoch} steps/epoch, batch {self.batch_size}, shard {self.shard_index}/{self.shard_count})")

    def epoch_order(self, epoch: int) -> np.ndarray:
        """The sample permutation of one epoch (same on every process)."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x5EED, int(epoch)]))
        return rng.permutation(self.num_samples)

    def batch_indices(self, step: int) -> np.ndarray:
        """Sample indices of this process's slice of the global batch at `step`."""
        epoch, i = divmod(int(step), self.steps_per_epoch)
        rows = self.epoch_order(epoch)[i * self.batch_size : (i + 1) * self.batch_size]
        b = self.local_batch_size
        return rows[self.shard_index * b : (self.shard_index + 1) * b]

    def load_sample(self, index: int, rng: np.random.Generator | None) -> dict:
        """One sample (no batch axis). `rng=None` or `augment=False`: no augmentation."""
        scene_i, tgt, *refs = (int(v) for v in self.samples[index])
        scene = self.scenes[scene_i]
        images = [dio.read_image(scene.frames[f]) for f in [tgt, *refs]]
        maps = []
        if self.pseudo_dir is not None:
            maps.append(folders.read_pseudo_depth(scene, tgt))
        if self.with_labels:
            maps.append(folders.read_label(scene, tgt))
        shapes = {a.shape[:2] for a in images + maps}
        if len(shapes) != 1:
            raise DataError(f"{scene.folder}: frame {scene.frames[tgt].name} and its references / pseudo depth / "
                            f"labels differ in size {sorted(shapes)} (expected one size per scene)")
        aug = transforms.sample_augment(rng) if (self.augment and rng is not None) else None
        images, K, maps = transforms.transform_sample(images, scene.K, self.height, self.width, aug, maps)
        out = {
            "tgt_img": images[0].astype(np.float32) / np.float32(255.0),
            "ref_imgs": np.stack(images[1:]).astype(np.float32) / np.float32(255.0),
            "K": K.astype(np.float32),
        }
        if self.pseudo_dir is not None:
            out["pseudo_depth"] = maps.pop(0)[:, :, None].astype(np.float32)
        if self.with_labels:
            out["label"] = maps.pop(0).astype(np.int32)
        return out

    def batch(self, step: int) -> dict:
        """The batch at global step `step` (this process's shard): a pure function of (seed, step)."""
        step = int(step)
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        offset = self.shard_index * self.local_batch_size
        samples = [
            self.load_sample(int(idx), np.random.default_rng(np.random.SeedSequence([self.seed, step, offset + j])))
            for j, idx in enumerate(self.batch_indices(step))
        ]
        return _stack(samples)

    def unaugmented_batch(self, indices) -> dict:
        """Samples `indices` (of `samples`, in that order) without augmentation: validation batches."""
        return _stack([self.load_sample(int(i), None) for i in indices])

    def iterate(self, start_step: int = 0, stop_step: int | None = None) -> Iterator[dict]:
        """Yield `batch(s)` for s = start_step, start_step + 1, ... (up to `stop_step`, exclusive;
        forever when None), prefetched by the worker processes."""
        if self.num_workers <= 0:
            step = int(start_step)
            while stop_step is None or step < stop_step:
                yield self.batch(step)
                step += 1
            return
        # concurrent.futures rather than multiprocessing.Pool: when a worker process dies (killed
        # for memory, a crash in a decoder) Pool silently replaces it and the lost batch is waited
        # for forever; the executor reports a broken pool instead, and the timeout turns any other
        # stall into an error that names the batch.
        pool = futures.ProcessPoolExecutor(self.num_workers, mp_context=multiprocessing.get_context("spawn"),
                                           initializer=_worker_init, initargs=(self,))
        try:
            pending: collections.deque = collections.deque()
            next_step = int(start_step)
            while True:
                while len(pending) < self.prefetch and (stop_step is None or next_step < stop_step):
                    pending.append((next_step, pool.submit(_worker_batch, next_step)))
                    next_step += 1
                if not pending:
                    return
                step, future = pending.popleft()
                try:
                    batch = future.result(timeout=self.worker_timeout)
                except futures.TimeoutError:
                    raise DataError(f"data loader: batch {step} not ready after {self.worker_timeout:g} s from "
                                    f"{self.num_workers} worker processes (stalled reading {self.root}?)") from None
                except BrokenProcessPool as e:
                    raise DataError(f"data loader: a worker process died while loading batch {step} from "
                                    f"{self.root} (killed for memory? try fewer workers; or a script that trains "
                                    "at its top level instead of under `if __name__ == \"__main__\":`, "
                                    "see the worker's error above)") from e
                yield batch
        finally:
            # Stop the workers rather than wait for them: one may be the stalled one.
            procs = list((getattr(pool, "_processes", None) or {}).values())  # public only from Python 3.14
            pool.shutdown(wait=False, cancel_futures=True)
            for proc in procs:
                proc.terminate()
            for proc in procs:
                proc.join(10)


_WORKER_LOADER: TrainLoader | None = None


def _worker_init(loader: TrainLoader) -> None:
    global _WORKER_LOADER
    import cv2

    cv2.setNumThreads(1)  # the workers are the parallelism; don't oversubscribe the cores
    _WORKER_LOADER = loader


def _worker_batch(step: int) -> dict:
    return _WORKER_LOADER.batch(step)


# ----------------------------------------------------------------------------------------------
# Evaluation

EVAL_SPLITS = ("val", "test", "nyu_labeled", "kitti_eigen", "ibims")


def eval_items(root, split: str, *, depth_scale: float | None = None, split_file=None, gt_root=None) -> list:
    """The items of an evaluation set (each with `.load()` -> dict, see `borejax.data.testsets`).

    - "val": frames of the scenes in `root/training/val.txt` with `depth/` GT (png / depth_scale,
      default 5000, NYU convention; pass 256 for KITTI sparse pngs; npy in metres).
    - "test": `root/testing/color` + `root/testing/depth` (same depth_scale rule).
    - "nyu_labeled": `root` is nyu_depth_v2_labeled.mat, `split_file` the official splits.mat
      (or 1-based indices, one per line); depth_scale default 1 (metres).
    - "kitti_eigen": `root` is the KITTI raw data, `split_file` the Eigen list (697 lines, velodyne GT)
      or, with `gt_root` (data_depth_annotated), the improved list (652 lines); depth_scale default 256.
    - "ibims": `root` holds imagelist.txt and the .mat files; depth_scale default 1 (metres).
    """
    if split == "val":
        return folders.validation_items(root, depth_scale=depth_scale or folders.NYU_PNG_SCALE)
    if split == "test":
        return folders.test_items(root, depth_scale=depth_scale or folders.NYU_PNG_SCALE)
    if split in ("nyu_labeled", "kitti_eigen") and split_file is None:
        raise DataError(f"split {split!r} needs split_file (the list of test images)")
    if split == "nyu_labeled":
        return testsets.nyu_labeled(root, split_file, depth_scale=depth_scale or testsets.NYU_MAT_SCALE)
    if split == "kitti_eigen":
        return testsets.kitti_eigen(root, split_file, gt_root=gt_root, depth_scale=depth_scale or testsets.KITTI_PNG_SCALE)
    if split == "ibims":
        return testsets.ibims(root, depth_scale=depth_scale or testsets.IBIMS_SCALE)
    raise DataError(f"unknown evaluation split {split!r} (expected one of {', '.join(EVAL_SPLITS)})")


def _stack(samples: list[dict]) -> dict:
    return {k: np.stack([s[k] for s in samples]) for k in samples[0]}


def eval_batches(root, split: str, *, height: int, width: int, batch_size: int, depth_scale: float | None = None,
                 split_file=None, gt_root=None, limit: int | None = None) -> Iterator[dict]:
    """Evaluation batches in file order: images resized to (height, width), GT at its own size.
    `limit` keeps only the first `limit` images."""
    if batch_size < 1:
        raise DataError(f"batch_size must be >= 1, got {batch_size}")
    items = eval_items(root, split, depth_scale=depth_scale, split_file=split_file, gt_root=gt_root)
    if limit is not None:
        items = items[:limit]
    chunk: list[dict] = []

    def flush():
        out = {"img": np.stack([c["img"] for c in chunk]), "depth": np.stack([c["depth"] for c in chunk]),
               "name": [c["name"] for c in chunk]}
        if "edges" in chunk[0]:
            out["edges"] = np.stack([c["edges"] for c in chunk])
        chunk.clear()
        return out

    for item in items:
        data = item.load()
        img = prepare.network_input(data["img"], height, width)  # as infer and the deployed predictor
        entry = {"img": img, "depth": data["depth"].astype(np.float32), "name": data["name"]}
        if "edges" in data:
            entry["edges"] = data["edges"]
        if chunk and chunk[0]["depth"].shape != entry["depth"].shape:
            yield flush()
        chunk.append(entry)
        if len(chunk) == batch_size:
            yield flush()
    if chunk:
        yield flush()

