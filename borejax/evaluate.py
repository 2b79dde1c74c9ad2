"""Evaluate a DepthNet checkpoint: the nine depth metrics and the depth boundary error (DBE).

Example::

    python -m borejax.evaluate --checkpoint runs/nyu --dataset nyu --data-dir data/nyu_test --json nyu.json

Reads a borejax checkpoint and a test set; prints a table and, with ``--json FILE``, writes the
same numbers as JSON (through a temporary name). Datasets (``--data-dir``):

- ``synthetic``: the built-in synthetic data's held-out ``testing/`` split (with no ``--data-dir``
  the default dataset of ``borejax.data.synthetic.ensure_default_dataset()``, rendered on first
  use); depth png / 5000.
- ``nyu``: an SC-Depth ``testing/{color,depth}`` folder (depth png / 5000), or the official
  ``nyu_depth_v2_labeled.mat`` with ``--split-file splits.mat`` (the 654 test images).
- ``kitti``: an SC-Depth ``testing/{color,depth}`` folder (depth png / 256), or the raw data with
  ``--split-file`` (Eigen list; ``--gt-root`` for the improved 652-image ground truth).
- ``ibims``: the iBims-1 folder (``imagelist.txt`` + .mat files, with edge maps).
- ``folder``: any ``testing/{color,depth}`` folder (``--depth-scale``, default 5000).

Protocol (the paper's, as SC-Depth's test script): per-image median scaling (``--no-median-scaling``
for metric models), valid ground truth 0.1 m < gt < cap, NYU crop rows 45:471 x columns 41:601 and
10 m cap, KITTI Garg crop and 80 m cap, other sets no crop and 10 m (iBims-1, synthetic indoor) or
80 m (folder) caps; ``--no-crop``, ``--min-depth`` and ``--max-depth`` override. DBE follows the
iBims-1 script v0.9; its GT edges are the dataset's edge maps where it has them (iBims-1) and Canny
on the GT depth otherwise (``--edges canny`` forces the latter); the source is printed and stored.

Network input size: ``--height``/``--width``, else the size a borejax checkpoint was trained at
(its ``borejax.json``), else the dataset's usual size (256x320; KITTI 256x832). So a training
workdir is evaluated at its validation size by default, as ``borejax.infer`` runs it.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from borejax import input_size

DATASETS = ("synthetic", "nyu", "kitti", "ibims", "folder")
# dataset → (metrics protocol name, default cap in metres, default network size)
_PROTOCOL = {
    "synthetic": ("synthetic", 10.0, (256, 320)),
    "nyu": ("nyu", 10.0, (256, 320)),
    "kitti": ("kitti", 80.0, (256, 832)),
    "ibims": ("ibims", 10.0, (256, 320)),
    "folder": ("folder", 80.0, (256, 320)),
}
EDGE_SOURCES = ("auto", "dataset", "canny")

__all__ = ["DATASETS", "evaluate_depth", "depth_batches", "main"]

def evaluate_depth(
    variables: Any,
    model: Any,
    batches: Iterable[Mapping[str, Any]],
    dataset: str,
    *,
    median_scaling: bool = True,
    crop: bool = True,
    min_depth: float = 0.1,
    max_depth: float | None = None,
    dbe: bool = True,
    edges: str = "auto",
    max_batches: int | None = None,
    progress: bool = False,
    baseline: bool = False,
) -> dict[str, Any]:
    """Depth metrics and DBE of ``model`` over ``batches`` (``eval_batches`` dicts).

    Args:
      variables, model: a DepthNet and its variables; the forward is jitted once and reused across
        calls (the trainer calls this every epoch).
      batches: dicts with ``img`` (B, H, W, 3) in [0, 1] at network size, ``depth`` (B, Hgt, Wgt)
        metres (0 = invalid), optional ``edges`` (B, Hgt, Wgt) bool.
      dataset: metrics protocol: "nyu" (crop, 10 m), "kitti" (Garg crop, 80 m) or another name
        (no crop; cap ``max_depth``, default from ``borejax.metrics``).
      crop: False evaluates the whole image (keeping the dataset's cap).
      edges: GT edges for DBE: "auto" (the batch's ``edges`` if present, else Canny on GT depth),
        "dataset" (require them), "canny".
      baseline: also score a constant prediction on the same pixels. With median scaling it is the
        GT median everywhere: the score a network that learned nothing about the image's layout
        gets, the reference a trained one must beat. Needs median scaling.

    Returns:
      ``{abs_diff, abs_rel, sq_rel, log10, rmse, rmse_log, a1, a2, a3, dbe_acc, dbe_comp}`` (means
      over images; DBE over images whose GT has edges) plus ``num_images`` and ``edge_source``;
      with ``baseline``, ``constant``: the nine depth metrics of the constant prediction (it has
      no edges, so no DBE).
    """
    from tqdm import tqdm

    from borejax import metrics

    if edges not in EDGE_SOURCES:
        raise ValueError(f"edges must be one of {EDGE_SOURCES}, got {edges!r}")
    if baseline and not median_scaling:
        raise ValueError("a constant prediction is a reference only with median scaling "
                         "(without it its score is just its arbitrary value)")
    cap = max_depth if max_depth is not None else metrics.MAX_DEPTH.get(dataset, metrics.GENERIC_MAX_DEPTH)
    protocol = dataset if crop else "none"
    from borejax.predict import depth_forward

    forward = depth_forward()
    rows, const_rows, accs, comps, sources = [], [], [], [], set()
    pad_to = None
    for k, batch in enumerate(tqdm(batches, desc="evaluate", unit="batch", disable=not progress)):
        if max_batches is not None and k >= max_batches:
            break
        img = np.asarray(batch["img"], np.float32)
        gt = np.asarray(batch["depth"], np.float32)
        n = img.shape[0]
        pad_to = pad_to or n  # pad a short last batch: one compile per evaluation size
        if n < pad_to:
            img = np.concatenate([img, np.zeros((pad_to - n,) + img.shape[1:], np.float32)])
        pred = np.asarray(forward(model, variables, img))[:n]
        rows.append(metrics.depth_errors_per_image(gt, pred, protocol, median_scaling,
                                                   min_depth=min_depth, max_depth=cap))
        if baseline:
            const_rows.append(metrics.depth_errors_per_image(gt, np.ones_like(pred), protocol, True,
                                                             min_depth=min_depth, max_depth=cap))
        if not dbe:
            continue
        have = "edges" in batch and edges != "canny"
        if edges == "dataset" and "edges" not in batch:
            raise ValueError("edges='dataset' but this dataset has no GT edge maps; use 'auto' or 'canny'")
        pred_full = metrics.resize_bilinear(pred[..., 0], gt.shape[1], gt.shape[2])
        for j in range(n):
            e_gt = np.asarray(batch["edges"][j], bool) if have else metrics.edges_from_depth(gt[j])
            sources.add("dataset edges" if have else "Canny on GT depth")
            acc, comp = metrics.depth_boundary_error(e_gt, pred_full[j])
            if math.isfinite(acc):
                accs.append(acc)
                comps.append(comp)
    empty = np.zeros((0, len(metrics.METRIC_NAMES)), np.float32)
    per_image = np.concatenate(rows) if rows else empty

    def means(table: np.ndarray) -> dict[str, float]:
        valid = table[~np.isnan(table).any(axis=1)]
        return {name: (float(valid[:, i].astype(np.float64).mean()) if len(valid) else float("nan"))
                for i, name in enumerate(metrics.METRIC_NAMES)}

    out: dict[str, Any] = means(per_image)
    out["dbe_acc"] = float(np.mean(accs)) if accs else float("nan")
    out["dbe_comp"] = float(np.mean(comps)) if comps else float("nan")
    out["num_images"] = int(per_image.shape[0])
    out["edge_source"] = " + ".join(sorted(sources)) if sources else "none"
    if baseline:
        out["constant"] = means(np.concatenate(const_rows) if const_rows else empty)
    return out


def depth_batches(dataset: str, data_dir: str | None, *, height: int, width: int, batch_size: int,
                  split_file: str | None = None, gt_root: str | None = None,
                  depth_scale: float | None = None, limit: int | None = None):
    """(root, eval_batches iterator) for a CLI dataset name; see the module docstring."""
    from borejax.data import pipeline
    from borejax.data.folders import KITTI_PNG_SCALE, NYU_PNG_SCALE

    if dataset == "synthetic":
        if data_dir is None:
            from borejax.data.synthetic import ensure_default_dataset

            data_dir = str(ensure_default_dataset())
        split, scale = "test", depth_scale or NYU_PNG_SCALE
    elif data_dir is None:
        raise ValueError(f"--dataset {dataset} needs --data-dir")
    elif dataset == "nyu":
        if str(data_dir).endswith(".mat"):
            split, scale = "nyu_labeled", depth_scale
        else:
            split, scale = "test", depth_scale or NYU_PNG_SCALE
    elif dataset == "kitti":
        split, scale = ("kitti_eigen", depth_scale) if split_file else ("test", depth_scale or KITTI_PNG_SCALE)
    elif dataset == "ibims":
        split, scale = "ibims", depth_scale
    elif dataset == "folder":
        split, scale = "test", depth_scale or NYU_PNG_SCALE
    else:
        raise ValueError(f"--dataset {dataset!r}: expected one of {', '.join(DATASETS)}")
    if not pathlib.Path(data_dir).exists():
        raise ValueError(f"--data-dir {data_dir}: no such file or folder")
    batches = pipeline.eval_batches(data_dir, split, height=height, width=width, batch_size=batch_size,
                                    depth_scale=scale, split_file=split_file, gt_root=gt_root, limit=limit)
    return data_dir, batches


def _json_numbers(values: Mapping[str, float]) -> dict:
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in values.items()}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m borejax.evaluate",
        description="Evaluate a borejax DepthNet checkpoint on a test set: abs_diff, abs_rel, sq_rel, "
                    "log10, rmse, rmse_log, δ<1.25^k (a1..a3) and the depth boundary error (dbe_acc, "
                    "dbe_comp). Reads the checkpoint and --data-dir; prints a table; --json writes "
                    "the results.",
        epilog="example: python -m borejax.evaluate --checkpoint runs/nyu --dataset nyu --data-dir "
               "data/nyu_test --json nyu.json",
    )
    p.add_argument("--checkpoint", required=True, help="borejax checkpoint folder or training workdir")
    p.add_argument("--dataset", required=True, choices=DATASETS, help="test set kind (see the module docs)")
    p.add_argument("--data-dir", help="dataset root (synthetic: optional, default built-in data)")
    p.add_argument("--split-file", help="NYU splits.mat / KITTI Eigen list, where the dataset needs one")
    p.add_argument("--gt-root", help="KITTI: data_depth_annotated root for the improved ground truth")
    p.add_argument("--depth-scale", type=float, help="GT png counts per metre (default per dataset)")
    p.add_argument("--height", type=int, help="network input height, multiple of 32 (default: the size the "
                                              "checkpoint was trained at, else per dataset)")
    p.add_argument("--width", type=int, help="network input width, multiple of 32 (default: as --height)")
    p.add_argument("--batch-size", type=int, default=4, help="images per forward pass (default 4)")
    p.add_argument("--limit", type=int, help="evaluate only the first N images")
    p.add_argument("--no-median-scaling", action="store_true", help="compare raw predictions (metric models)")
    p.add_argument("--no-crop", action="store_true", help="no NYU / Garg evaluation crop")
    p.add_argument("--min-depth", type=float, default=0.1, help="valid GT above this (default 0.1 m)")
    p.add_argument("--max-depth", type=float, help="cap in metres (default: nyu/ibims/synthetic 10, kitti/folder 80)")
    p.add_argument("--edges", choices=EDGE_SOURCES, default="auto",
                   help="DBE ground-truth edges: dataset edge maps, Canny on GT depth, or auto (default)")
    p.add_argument("--no-dbe", action="store_true", help="skip the depth boundary error")
    p.add_argument("--baseline", action="store_true",
                   help="also score a constant prediction (median-scaled: the GT median everywhere), "
                        "the reference a trained network must beat")
    p.add_argument("--json", help="also write the results to this JSON file")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from borejax import metrics
    from borejax.data import DataError
    from borejax.data.io import write_json
    from borejax.predict import UserError, load_depthnet

    args = build_parser().parse_args(argv)
    protocol, cap, (h_def, w_def) = _PROTOCOL[args.dataset]
    try:
        if args.batch_size < 1:
            raise UserError(f"--batch-size {args.batch_size}: must be at least 1")
        json_path = pathlib.Path(args.json) if args.json else None
        if json_path is not None and not json_path.parent.is_dir():
            raise UserError(f"--json {json_path}: folder {json_path.parent} does not exist")
        model, variables, meta = load_depthnet(args.checkpoint)
        # A borejax training run records its input size; converted official weights do not, and
        # were trained at the dataset's usual size. The same default as borejax.infer.
        height = args.height or int(meta.get("height", h_def))
        width = args.width or int(meta.get("width", w_def))
        for flag, v in (("--height", height), ("--width", width)):
            if msg := input_size.problem(flag, v):
                raise UserError(msg)
        if args.baseline and args.no_median_scaling:
            raise UserError("--baseline needs median scaling (drop --no-median-scaling)")
        try:
            data_dir, batches = depth_batches(args.dataset, args.data_dir, height=height, width=width,
                                              batch_size=args.batch_size, split_file=args.split_file,
                                              gt_root=args.gt_root, depth_scale=args.depth_scale, limit=args.limit)
            results = evaluate_depth(
                variables, model, batches, protocol, median_scaling=not args.no_median_scaling,
                crop=not args.no_crop, min_depth=args.min_depth,
                max_depth=args.max_depth if args.max_depth is not None else cap, dbe=not args.no_dbe,
                edges=args.edges, progress=not args.no_progress, baseline=args.baseline)
        except (DataError, ValueError) as exc:
            raise UserError(str(exc)) from None
        if results["num_images"] == 0:
            raise UserError(f"--data-dir {data_dir}: no test images found")
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    table = {k: v for k, v in results.items() if k in metrics.METRIC_NAMES + metrics.DBE_NAMES}
    const = results.get("constant")
    print(f"{args.dataset}: {results['num_images']} images at {height}x{width}, "
          f"median scaling {'off' if args.no_median_scaling else 'on'}, "
          f"crop {'off' if args.no_crop else 'on'}, depth in ({args.min_depth}, "
          f"{args.max_depth if args.max_depth is not None else cap}) m, DBE edges: {results['edge_source']}")
    print(metrics.format_table({"network": table, "constant prediction": const} if const else table))
    if json_path is not None:
        record = {
            "checkpoint": str(args.checkpoint), "dataset": args.dataset, "data_dir": str(data_dir),
            "height": height, "width": width,
            "protocol": {"median_scaling": not args.no_median_scaling, "crop": not args.no_crop,
                         "min_depth": args.min_depth,
                         "max_depth": args.max_depth if args.max_depth is not None else cap,
                         "dbe_edges": results["edge_source"]},
            "num_images": results["num_images"],
            "metrics": _json_numbers(table),
        }
        if const:
            record["constant_prediction"] = _json_numbers(const)
        write_json(json_path, record)
        print(f"wrote {json_path}")
    return 0


if __name__ == "__main__":
    # The command line only: a program calling main() keeps its own process and JAX settings.
    from borejax import runtime

    runtime.program_defaults(cache=True)
    sys.exit(main())
