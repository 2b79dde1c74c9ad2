"""Procedural synthetic indoor video: the dataset borejax trains on when given nothing else.

A deterministic numpy ray caster renders rooms (floor, four walls, ceiling, pictures on the walls)
with 3-10 boxes, spheres and cylinders, seen by a camera that moves smoothly through the room.
Textures are functions of the surface point in room / object coordinates (value-noise fBm at several
scales, checkers, wood-like stripes) and shading is Lambertian from one fixed point light with hard
shadows, so a surface point has the same colour in every frame: warping a frame with the true depth
and relative pose reproduces its neighbour, which is what self-supervised training needs.

Per frame it stores RGB, metric depth, semantic labels, and simulated teacher pseudo depth: the true
disparity times a smooth low-frequency field, then an unknown per-frame affine map in disparity
(scale and shift), converted back to depth. Depth edges stay exactly where the true ones are.

Output layout (SC-Depth style; `<s>` is a scene, `<f>` a 6-digit frame number)::

    DIR/README.txt                 this layout, in words
    DIR/synthetic.json             the generator settings (version, sizes, seed)
    DIR/classes.txt                one semantic class name per line; line i is label i
    DIR/training/train.txt         training scene names, one per line
    DIR/training/val.txt           validation scene names
    DIR/training/<s>/<f>.png       RGB frames, 8-bit
    DIR/training/<s>/cam.txt       3x3 K at the stored resolution
    DIR/training/<s>/poses.txt     camera-to-world 3x4 [R|t] per frame, 12 numbers per line, row-major;
                                   camera axes x right, y down, z forward; world z up, metres
    DIR/training/<s>/depth/<f>.png GT depth, uint16, metres x 5000 (NYU convention)
    DIR/training/<s>/label/<f>.png semantic labels, uint8 (see classes.txt)
    DIR/training/<s>/pseudo_depth/<f>.png   pseudo depth, uint16, arbitrary per-frame unit
    DIR/training/<s>/pseudo_depth/scale.txt "<f>.png <units per count>" per line: pseudo depth in its
                                   own (unknown-affine) unit is count x scale; only its shape matters
    DIR/testing/color/<s>_<f>.png  held-out scenes, RGB
    DIR/testing/depth/<s>_<f>.png  their GT depth, uint16, metres x 5000
    DIR/.complete                  written last: the dataset is finished

Same settings -> byte-identical files (fixed png compression, fixed float formatting, per-scene
seeds that do not depend on the number of worker processes).

Example::

    python -m borejax.data.synthetic --output /tmp/synth --scenes 3 --frames 12 \\
        --height 128 --width 160 --seed 3
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import os
import pathlib
import re
import shutil
import sys
from concurrent import futures
from concurrent.futures.process import BrokenProcessPool
from typing import Sequence

import numpy as np

from borejax.data import DataError, check_not_starting_worker
from borejax.data import io as dio
from borejax.data.folders import LABEL_DIR, PSEUDO_DIR
from borejax.data.render import render_frame, simulate_pseudo_depth
from borejax.data.rooms import CLASS_NAMES, NUM_CLASSES, Scene, make_scene, nyu_like_intrinsics  # noqa: F401 (NUM_CLASSES: public here)

FORMAT_VERSION = 1
DEPTH_PNG_SCALE = 5000.0  # NYU convention: uint16 / 5000 -> metres (so at most 13.1 m)
MARKER = ".complete"
ENV_VAR = "BOREJAX_DATA"


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """Sizes of a synthetic dataset (`python -m borejax.data.synthetic`'s defaults). The built-in
    training set is `BUILTIN`, below."""

    scenes: int = 10
    val_scenes: int = 2
    test_scenes: int = 2
    frames: int = 48
    test_frames: int = 20
    height: int = 128
    width: int = 160
    seed: int = 0
    supersample: int = 2  # RGB is rendered at supersample^2 rays per pixel and box-filtered
    test_stride: int = 3  # held-out scenes keep every test_stride-th frame of their trajectory

    def validate(self) -> None:
        if self.scenes < 1 or self.val_scenes < 0 or self.test_scenes < 0:
            raise DataError(f"scene counts must be >= 1 (train) and >= 0 (val, test), got {self}")
        if self.frames < 3:
            raise DataError(f"--frames must be >= 3 (a sample is frames t-1, t, t+1), got {self.frames}")
        if self.test_scenes and self.test_frames < 1:
            raise DataError(f"--test-frames must be >= 1, got {self.test_frames}")
        if self.height < 8 or self.width < 8:
            raise DataError(f"--height/--width must be >= 8, got {self.height}x{self.width}")
        if self.supersample < 1 or self.test_stride < 1:
            raise DataError("supersample and test_stride must be >= 1")

    def to_json(self) -> str:
        return json.dumps({"format_version": FORMAT_VERSION, **dataclasses.asdict(self)}, sort_keys=True, indent=1) + "\n"


# The built-in training set (`ensure_default_dataset`, the trainer's default): 100 training and 8
# validation rooms of 10 frames, 4 held-out rooms of 20 frames. Many short rooms rather than a few
# long ones: a network trained on 10 rooms learns those rooms, not depth (BENCHMARKS.md).
BUILTIN = SyntheticConfig(scenes=100, val_scenes=8, test_scenes=4, frames=10)


# ----------------------------------------------------------------------------------------------
# Dataset writing

_TRAIN, _TEST = 0, 1


def _scene_names(cfg: SyntheticConfig):
    train = [f"scene_{i:03d}" for i in range(cfg.scenes)]
    val = [f"scene_{cfg.scenes + i:03d}" for i in range(cfg.val_scenes)]
    test = [f"test_{i:03d}" for i in range(cfg.test_scenes)]
    return train, val, test


def _scene_for(cfg: SyntheticConfig, kind: int, index: int) -> Scene:
    if kind == _TRAIN:
        return make_scene((cfg.seed, _TRAIN, index), cfg.frames, 1)
    return make_scene((cfg.seed, _TEST, index), cfg.test_frames, cfg.test_stride)


def _render_chunk(args) -> list[tuple[int, float]]:
    """Render frames [start, stop) of one scene into `folder`; returns (frame, pseudo scale)."""
    cfg, kind, index, start, stop, root, name = args
    scene = _scene_for(cfg, kind, index)
    K = nyu_like_intrinsics(cfg.height, cfg.width)
    root = pathlib.Path(root)
    scales = []
    for f in range(start, stop):
        out = render_frame(scene, scene.c2w[f], K, cfg.height, cfg.width, cfg.supersample)
        depth_png = np.clip(np.round(out["depth"].astype(np.float64) * DEPTH_PNG_SCALE), 0, 65535).astype(np.uint16)
        if kind == _TRAIN:
            folder = root / "training" / name
            dio.write_png(folder / f"{f:06d}.png", out["rgb"], rgb=True)
            dio.write_png(folder / "depth" / f"{f:06d}.png", depth_png)
            dio.write_png(folder / LABEL_DIR / f"{f:06d}.png", out["label"])
            pseudo = simulate_pseudo_depth(out["depth"], (cfg.seed, 2, index, f))
            scale = float(pseudo.max()) / 65535.0
            dio.write_png(folder / PSEUDO_DIR / f"{f:06d}.png",
                          np.clip(np.round(pseudo / scale), 1, 65535).astype(np.uint16))
            scales.append((f, scale))
        else:
            dio.write_png(root / "testing" / "color" / f"{name}_{f:06d}.png", out["rgb"], rgb=True)
            dio.write_png(root / "testing" / "depth" / f"{name}_{f:06d}.png", depth_png)
    return scales


_README = """borejax synthetic dataset (procedural indoor video), format version {version}.

training/train.txt, training/val.txt  scene names (one per line) for training / validation
training/<scene>/<frame>.png          RGB, 8-bit
training/<scene>/cam.txt              3x3 K at the stored resolution ({height}x{width})
training/<scene>/poses.txt            camera-to-world 3x4 [R|t] per frame (12 numbers, row-major);
                                      camera x right, y down, z forward; world z up; metres
training/<scene>/depth/<frame>.png    ground-truth depth, uint16 = metres x 5000
training/<scene>/label/<frame>.png    semantic labels, uint8, classes in classes.txt
training/<scene>/pseudo_depth/<frame>.png  simulated teacher depth, uint16, unknown per-frame affine
                                      (in disparity) and smooth warp of the truth; sharp boundaries
training/<scene>/pseudo_depth/scale.txt    "<file> <units per count>" per frame
testing/color/<scene>_<frame>.png     held-out scenes, RGB
testing/depth/<scene>_<frame>.png     their ground truth, uint16 = metres x 5000
"""


def generate(output: str | os.PathLike, config: SyntheticConfig = SyntheticConfig(), *, workers: int | None = None,
             progress: bool = True, overwrite: bool = False) -> pathlib.Path:
    """Render a dataset into `output` (through a temporary folder renamed at the end)."""
    from tqdm import tqdm

    check_not_starting_worker("borejax.data.synthetic.generate")
    config.validate()
    output = pathlib.Path(output)
    train, val, test = _scene_names(config)
    K = nyu_like_intrinsics(config.height, config.width)
    chunk = 8
    tasks = []
    for i, name in enumerate(train + val):
        tasks += [(config, _TRAIN, i, a, min(a + chunk, config.frames), None, name) for a in range(0, config.frames, chunk)]
    for i, name in enumerate(test):
        tasks += [(config, _TEST, i, a, min(a + chunk, config.test_frames), None, name) for a in range(0, config.test_frames, chunk)]
    total = len(train + val) * config.frames + len(test) * config.test_frames
    workers = max(1, min(os.cpu_count() or 1, 2) if workers is None else workers)

    with dio.atomic_directory(output, overwrite=overwrite) as tmp:
        dio.write_text(tmp / "synthetic.json", config.to_json())
        dio.write_text(tmp / "README.txt", _README.format(version=FORMAT_VERSION, height=config.height, width=config.width))
        dio.write_text(tmp / "classes.txt", "".join(c + "\n" for c in CLASS_NAMES))
        dio.write_text(tmp / "training" / "train.txt", "".join(n + "\n" for n in train))
        dio.write_text(tmp / "training" / "val.txt", "".join(n + "\n" for n in val))
        if test:
            (tmp / "testing" / "color").mkdir(parents=True)
            (tmp / "testing" / "depth").mkdir(parents=True)
        tasks = [t[:5] + (str(tmp),) + t[6:] for t in tasks]
        scales: dict[str, list] = {n: [] for n in train + val}
        bar = tqdm(total=total, desc=f"rendering synthetic dataset into {output}", unit="frame", disable=not progress)
        if workers == 1:
            results = map(_render_chunk, tasks)
            pool = None
        else:
            # spawn: safe even when the caller has already started JAX's threads. An executor, not
            # multiprocessing.Pool: Pool replaces a worker that dies (killed for memory, or failing
            # as it starts: check_not_starting_worker) and then waits forever for its chunk.
            pool = futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
            results = pool.map(_render_chunk, tasks)
        try:
            for task, res in zip(tasks, results):
                if task[1] == _TRAIN:
                    scales[task[6]] += res
                bar.update(task[4] - task[3])
        except BrokenProcessPool as e:
            raise DataError(f"rendering {output}: a worker process died (killed for memory? or a script that calls "
                            "this at its top level instead of under `if __name__ == \"__main__\":`; "
                            "see the worker's error above)") from e
        finally:
            bar.close()
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
        for i, name in enumerate(train + val):
            folder = tmp / "training" / name
            scene = _scene_for(config, _TRAIN, i)
            dio.write_text(folder / "cam.txt", dio.format_matrix(K))
            dio.write_text(folder / "poses.txt", dio.format_matrix(scene.c2w[:, :3, :4].reshape(-1, 12)))
            dio.write_text(folder / PSEUDO_DIR / "scale.txt",
                           "".join(f"{f:06d}.png {s:.9g}\n" for f, s in sorted(scales[name])))
        dio.write_text(tmp / MARKER, config.to_json())
    return output


def default_cache_dir() -> pathlib.Path:
    """Where the built-in dataset lives: $BOREJAX_DATA, else $XDG_CACHE_HOME/borejax/synthetic-v<N>."""
    if os.environ.get(ENV_VAR):
        return pathlib.Path(os.environ[ENV_VAR]).expanduser()
    base = pathlib.Path(os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache")
    return base / "borejax" / f"synthetic-v{FORMAT_VERSION}"


def _is_complete(root: pathlib.Path, config: SyntheticConfig) -> bool:
    marker = root / MARKER
    return marker.is_file() and marker.read_text() == config.to_json()


def ensure_default_dataset(cache_dir: str | os.PathLike | None = None, *, config: SyntheticConfig | None = None,
                           progress: bool = True) -> pathlib.Path:
    """Path of the built-in synthetic dataset (SC-Depth layout; `BUILTIN` unless `config` is
    given), rendering it on first use.

    `cache_dir` is the dataset folder itself; default `$BOREJAX_DATA`, else
    `~/.cache/borejax/synthetic-v1`. A folder whose `.complete` marker is missing or records other
    settings (an interrupted or older run) is rendered again; a folder that is not a borejax
    synthetic dataset at all is never deleted (DataError). Rendering uses spawned worker processes,
    so a script calling this must do so under `if __name__ == "__main__":`."""
    import fcntl

    config = config or BUILTIN
    root = pathlib.Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    if _is_complete(root, config):
        print(f"borejax: synthetic dataset at {root}", file=sys.stderr)
        return root
    check_not_starting_worker("ensure_default_dataset")  # before the lock: the parent holds it
    root.parent.mkdir(parents=True, exist_ok=True)
    lock_path = root.parent / f".{root.name}.lock"
    with open(lock_path, "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:  # another process (e.g. a pytest worker) is rendering it
            print(f"borejax: waiting for another process to finish rendering {root} (lock {lock_path})",
                  file=sys.stderr, flush=True)
            fcntl.flock(lock, fcntl.LOCK_EX)
        if _is_complete(root, config):
            print(f"borejax: synthetic dataset at {root}", file=sys.stderr)
            return root
        # Holding the lock, no render into `root` is running: temporary folders left beside it were
        # a killed run's (atomic_directory cleans up only after an exception).
        ours_partial = re.compile(rf"\.{re.escape(root.name)}\.[^.]+\.partial")  # atomic_directory's names
        for stale in root.parent.iterdir():
            if ours_partial.fullmatch(stale.name):
                shutil.rmtree(stale, ignore_errors=True)
        if root.exists():
            ours = (root / "synthetic.json").is_file() or (root.is_dir() and not any(root.iterdir()))
            if not ours:
                raise DataError(f"{root}: exists but is not a borejax synthetic dataset (no {MARKER} or "
                                f"synthetic.json); remove it or point {ENV_VAR} / cache_dir elsewhere")
        print(f"borejax: rendering the synthetic dataset into {root} (first use)", file=sys.stderr)
        generate(root, config, progress=progress, overwrite=True)
        print(f"borejax: synthetic dataset at {root}", file=sys.stderr)
    return root


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m borejax.data.synthetic",
        description="Render a procedural indoor video dataset in the SC-Depth layout: writes DIR/training/<scene>/ "
        "(RGB pngs, cam.txt, poses.txt, depth/, label/, pseudo_depth/), DIR/training/{train,val}.txt and "
        "DIR/testing/{color,depth}/. Reads nothing. The same arguments give byte-identical files.",
        epilog="example: python -m borejax.data.synthetic --output /tmp/synth --scenes 3 --frames 12 "
        f"--height 128 --width 160 --seed 3. The trainer's built-in set is --scenes {BUILTIN.scenes} "
        f"--val-scenes {BUILTIN.val_scenes} --test-scenes {BUILTIN.test_scenes} --frames {BUILTIN.frames}.",
    )
    d = SyntheticConfig()
    parser.add_argument("--output", required=True, help="dataset folder to create (must not exist unless --overwrite)")
    parser.add_argument("--scenes", type=int, default=d.scenes, help=f"training scenes (default {d.scenes})")
    parser.add_argument("--val-scenes", type=int, default=d.val_scenes, help=f"validation scenes (default {d.val_scenes})")
    parser.add_argument("--test-scenes", type=int, default=d.test_scenes, help=f"held-out scenes in testing/ (default {d.test_scenes})")
    parser.add_argument("--frames", type=int, default=d.frames, help=f"frames per training/validation scene (default {d.frames})")
    parser.add_argument("--test-frames", type=int, default=d.test_frames, help=f"frames per held-out scene (default {d.test_frames})")
    parser.add_argument("--height", type=int, default=d.height, help=f"render height (default {d.height})")
    parser.add_argument("--width", type=int, default=d.width, help=f"render width (default {d.width})")
    parser.add_argument("--seed", type=int, default=d.seed, help=f"random seed (default {d.seed})")
    parser.add_argument("--supersample", type=int, default=d.supersample, help=f"RGB rays per pixel per axis (default {d.supersample})")
    parser.add_argument("--workers", type=int, default=None, help="render processes (default: min(2, CPU count))")
    parser.add_argument("--overwrite", action="store_true", help="replace DIR if it exists")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    config = SyntheticConfig(scenes=args.scenes, val_scenes=args.val_scenes, test_scenes=args.test_scenes,
                             frames=args.frames, test_frames=args.test_frames, height=args.height, width=args.width,
                             seed=args.seed, supersample=args.supersample)
    try:
        out = generate(args.output, config, workers=args.workers, progress=not args.no_progress, overwrite=args.overwrite)
    except DataError as e:
        parser.error(str(e))
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
