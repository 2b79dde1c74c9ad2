"""Section `pose`: a trained PoseNet against the true camera motion of scenes that have it.

For every pair of consecutive frames (t, t+1) of the dataset's validation scenes (any scene folder
with a `poses.txt` of camera-to-world 3x4 matrices, as the synthetic renderer writes), PoseNet's
target->reference pose is compared with the true relative pose in the losses' convention. The
network's translation is only known up to the depth network's scale, so it is brought to metres
with that frame's ratio of true to predicted median depth. A rotation error equal to the true
rotation's size means the network does no better than predicting no rotation at all.

  python tools/bench.py pose --checkpoint WORKDIR          # built-in synthetic data, validation rooms
  python tools/bench.py pose --checkpoint WORKDIR --data DIR --split train
"""

from __future__ import annotations

import argparse

import numpy as np

CHUNK = 8  # frames per network call
DESCRIPTION = "PoseNet against the true relative poses (poses.txt) of consecutive frames, per scene"
COLUMNS = [
    ("scene", "scene"),
    ("pairs", "pairs"),
    ("t_true_cm", "true translation cm"),
    ("t_ratio_median", "length ratio (median)"),
    ("cos_median", "t direction cos (median)"),
    ("cos_gt_0_9", "cos > 0.9"),
    ("rot_true_deg", "true rotation deg"),
    ("rot_error_deg", "rotation error deg"),
    ("scale_cv", "depth scale cv"),
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default=None,
                        help="training workdir (its export/depthnet and export/posenet) or a folder holding "
                             "depthnet/ and posenet/ checkpoints (required)")
    parser.add_argument("--data", default=None, help="dataset root in SC-Depth layout whose scene folders have "
                        "poses.txt and depth/ (default: the built-in synthetic dataset)")
    parser.add_argument("--split", default="val", choices=("train", "val"),
                        help="scene list: training/<split>.txt (default: val)")


def pose_errors(true_vecs: np.ndarray, pred_vecs: np.ndarray, depth_ratio: np.ndarray) -> dict:
    """Per-pair errors of (N, 6) pose vectors (tx, ty, tz, rx, ry, rz; Euler angles in radians).

    `depth_ratio` (N,): true / predicted median depth of each pair's target frame, which brings the
    predicted translation to metres. Returns arrays: true translation length (m), ratio of the
    scaled predicted to the true length, cosine between the two directions, the true rotation's
    size and the rotation error (degrees, the norm of the Euler-angle difference; both small here).
    """
    true_vecs, pred_vecs = np.asarray(true_vecs, np.float64), np.asarray(pred_vecs, np.float64)
    t_true, t_pred = true_vecs[:, :3], pred_vecs[:, :3] * np.asarray(depth_ratio, np.float64)[:, None]
    n_true, n_pred = np.linalg.norm(t_true, axis=1), np.linalg.norm(t_pred, axis=1)
    cos = np.sum(t_true * t_pred, axis=1) / np.maximum(n_true * n_pred, 1e-12)
    return {
        "t_true": n_true,
        "t_ratio": n_pred / np.maximum(n_true, 1e-12),
        "cos": cos,
        "rot_true_deg": np.degrees(np.linalg.norm(true_vecs[:, 3:], axis=1)),
        "rot_error_deg": np.degrees(np.linalg.norm(pred_vecs[:, 3:] - true_vecs[:, 3:], axis=1)),
    }


def _summary(name: str, err: dict, scale_cv: float | None) -> dict:
    return {
        "scene": name,
        "pairs": int(len(err["cos"])),
        "t_true_cm": 100.0 * float(np.mean(err["t_true"])),
        "t_ratio_median": float(np.median(err["t_ratio"])),
        "cos_median": float(np.median(err["cos"])),
        "cos_gt_0_9": float(np.mean(err["cos"] > 0.9)),
        "rot_true_deg": float(np.mean(err["rot_true_deg"])),
        "rot_error_deg": float(np.mean(err["rot_error_deg"])),
        "scale_cv": scale_cv,
    }


def _in_chunks(fn, *arrays: np.ndarray, size: int = CHUNK) -> np.ndarray:
    """`fn` over the leading axis in chunks of `size` (the last one padded): one compile per
    network, and memory that does not grow with the length of a scene."""
    n = len(arrays[0])
    out = []
    for start in range(0, n, size):
        part = [a[start:start + size] for a in arrays]
        pad = size - len(part[0])
        if pad:
            part = [np.concatenate([p, np.repeat(p[-1:], pad, axis=0)]) for p in part]
        out.append(np.asarray(fn(*part))[:size - pad])
    return np.concatenate(out)


def _checkpoint_dirs(path) -> tuple:
    import pathlib

    root = pathlib.Path(path)
    for base in (root / "export", root):
        if (base / "depthnet").is_dir() and (base / "posenet").is_dir():
            return base / "depthnet", base / "posenet"
    raise SystemExit(f"bench pose: --checkpoint {path}: expected a training workdir with export/depthnet and "
                     f"export/posenet, or a folder with depthnet/ and posenet/")


def run(args: argparse.Namespace) -> dict:
    import pathlib

    import jax

    from borejax.checkpoint import load_variables
    from borejax.data import folders, transforms
    from borejax.data import io as dio
    from borejax.data.rooms import pose_vector, relative_pose
    from borejax.data.synthetic import ensure_default_dataset
    from borejax.infer import UserError, load_depthnet
    from borejax import ops
    from borejax.models import PoseNet, normalize_image

    if not args.checkpoint:
        raise SystemExit("bench pose: --checkpoint WORKDIR is required")
    depth_dir, pose_dir = _checkpoint_dirs(args.checkpoint)
    try:
        depth_net, depth_vars, meta = load_depthnet(depth_dir)
        pose_vars, pose_meta = load_variables(pose_dir)
    except (UserError, FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"bench pose: {exc}") from None
    if pose_meta.get("model") != "posenet":
        raise SystemExit(f"bench pose: {pose_dir} holds a {pose_meta.get('model')!r} model, expected 'posenet'")
    height, width = int(meta.get("height", 96)), int(meta.get("width", 128))
    root = pathlib.Path(args.data or ensure_default_dataset(progress=False))
    try:
        scenes = folders.read_scene_list(root, args.split)
    except folders.DataError as exc:
        raise SystemExit(f"bench pose: {exc}") from None
    if args.quick:
        scenes = scenes[:1]
    pose_net = PoseNet(ops=ops.for_backend())
    pose_jit = jax.jit(lambda a, b: pose_net.apply(pose_vars, normalize_image(a), normalize_image(b), train=False))
    depth_jit = jax.jit(lambda x: depth_net.apply(depth_vars, normalize_image(x), train=False))
    pose_fn = lambda a, b: _in_chunks(pose_jit, a, b)  # noqa: E731
    depth_fn = lambda x: _in_chunks(depth_jit, x)  # noqa: E731

    rows, parts = [], []
    for name in scenes:
        folder = root / "training" / name
        poses_file = folder / "poses.txt"
        if not poses_file.is_file():
            raise SystemExit(f"bench pose: {poses_file} not found (the section needs true camera poses)")
        try:
            scene = folders.load_scene(folder, pseudo_dir=None, with_depth=True, min_frames=2)
        except folders.DataError as exc:
            raise SystemExit(f"bench pose: {exc}") from None
        c2w = np.loadtxt(poses_file).reshape(-1, 3, 4)
        if len(c2w) != len(scene.frames):
            raise SystemExit(f"bench pose: {poses_file}: {len(c2w)} poses for {len(scene.frames)} frames")
        imgs = np.stack([transforms.resize(dio.read_image(f), height, width) for f in scene.frames]).astype(np.float32) / 255.0
        gt = np.stack([transforms.resize(dio.read_depth(f, folders.NYU_PNG_SCALE), height, width, nearest=True)
                       for f in scene.depth])
        pred_depth = depth_fn(imgs)[..., 0]
        valid = gt > 0
        ratio = np.array([np.median(g[v]) / np.median(p[v]) for g, p, v in zip(gt, pred_depth, valid)])
        pred = pose_fn(imgs[:-1], imgs[1:])
        true = np.stack([pose_vector(relative_pose(c2w[i], c2w[i + 1])) for i in range(len(c2w) - 1)])
        err = pose_errors(true, pred, ratio[:-1])
        parts.append(err)
        rows.append(_summary(name, err, float(np.std(ratio) / np.mean(ratio))))
    total = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    rows.append(_summary("all", total, None))
    return {
        "rows": rows,
        "columns": COLUMNS,
        "notes": [
            f"checkpoint {args.checkpoint}; data {root} ({args.split}: {len(scenes)} scenes); input {height}x{width}",
            "pairs (t, t+1); length ratio: predicted translation x (true / predicted median depth of frame t) over the "
            "true one; rotation error: norm of the Euler-angle difference, to compare with the true rotation",
            "depth scale cv: spread of the true / predicted median-depth ratio over a scene's frames",
        ],
    }
