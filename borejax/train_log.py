"""What training shows and leaves behind: metrics.jsonl, TensorBoard, curves.png, console lines.

`borejax.train` writes through these; nothing here trains.
"""

from __future__ import annotations

import json
import os
import pathlib
import time

import numpy as np

# One colour per stage in both panels (matplotlib's default cycle would give stage 1 a
# different colour on the left, where the teacher's loss comes first, than on the right).
STAGE_COLORS = {"teacher": "tab:blue", "stage1": "tab:orange", "stage2": "tab:green"}
METRIC_NAMES = {"abs_rel": "AbsRel", "photo": "photometric loss"}


class Logger:
    """metrics.jsonl + TensorBoard, written by process 0 only (`active`)."""

    def __init__(self, workdir: pathlib.Path, active: bool):
        self.active = active
        self.path = workdir / "metrics.jsonl"
        self._tb = None
        if self.active:
            from tensorboardX import SummaryWriter
            self._tb = SummaryWriter(str(workdir / "tb"))

    def scalars(self, stage: str, step: int, values: dict, kind: str = "train") -> None:
        if not self.active:
            return
        record = {"stage": stage, "kind": kind, "step": int(step), "time": time.time(),
                  **{k: float(v) for k, v in values.items()}}
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        for k, v in values.items():
            self._tb.add_scalar(f"{stage}/{kind}/{k}", float(v), int(step))

    def images(self, stage: str, step: int, depths: np.ndarray) -> None:
        if not self.active:
            return
        from borejax.viz import colorize
        for i, d in enumerate(depths):
            self._tb.add_image(f"{stage}/val_depth/{i}", colorize(d, invert=True), int(step), dataformats="HWC")

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def curves_figure(records: list[dict]):
    """The learning-curves figure of `metrics.jsonl` records: train loss and validation AbsRel
    (or, with photometric validation, the validation photometric loss)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    key = "abs_rel" if any("abs_rel" in r for r in records if r["kind"] == "val") else "photo"
    # Stage 2 continues stage 1: draw it after stage 1's last step.
    stage1_steps = [r["step"] for r in records if r["stage"] == "stage1"]
    offset = {"teacher": 0, "stage1": 0, "stage2": (max(stage1_steps) + 1) if stage1_steps else 0}
    for stage, color in STAGE_COLORS.items():
        tr = [r for r in records if r["stage"] == stage and r["kind"] == "train"]
        va = [r for r in records if r["stage"] == stage and r["kind"] == "val" and key in r]
        if tr:
            axes[0].plot([r["step"] + offset[stage] for r in tr], [r["loss"] for r in tr], color=color, label=stage)
        if va:
            axes[1].plot([r["step"] + offset[stage] for r in va], [r[key] for r in va], "o-", color=color,
                         label=stage)
        for kind, ls, label in (("val_untrained", "--", "untrained"), ("val_constant", ":", "constant prediction")):
            ref = [r for r in records if r["stage"] == stage and r["kind"] == kind]
            if ref and key in ref[-1]:
                axes[1].axhline(ref[-1][key], color="gray", ls=ls, label=label)
    axes[0].set(title="training loss", xlabel="step (stage 2 after stage 1)", yscale="log")
    title = "validation AbsRel (median-scaled)" if key == "abs_rel" else "validation photometric loss"
    axes[1].set(title=title, xlabel="step (stage 2 after stage 1)")
    for ax in axes:
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend()
    fig.tight_layout()
    return fig


def plot_curves(workdir: pathlib.Path) -> pathlib.Path | None:
    """Learning curves (train loss, validation AbsRel) of every stage as `workdir/curves.png`."""
    path = workdir / "metrics.jsonl"
    if not path.exists():
        return None
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    fig = curves_figure(records)
    import matplotlib.pyplot as plt

    out = workdir / "curves.png"
    tmp = out.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, out)
    return out


def format_row(stage: str, epoch: int, values: dict, what: str = "validation") -> str:
    """A stage's validation values as a small table for the console."""
    keys = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "dbe_acc", "dbe_comp"]
    if "abs_rel" not in values:  # photometric validation
        keys = ["photo"]
    head = " ".join(f"{k:>9}" for k in keys)
    vals = " ".join(f"{values[k]:9.4f}" if k in values else f"{'-':>9}" for k in keys)
    return f"[{stage} epoch {epoch}] {what}\n  {head}\n  {vals}"


def exported_stage(results: dict) -> str | None:
    """The stage whose best weights go to workdir/export: the last depth stage that ran."""
    return next((s for s in ("stage2", "stage1") if s in results), None)


def summary_lines(results: dict, workdir: pathlib.Path) -> list[str]:
    """The end-of-run summary: each stage's best validation AbsRel (or photometric loss), and
    which weights export/ holds. Stage 2 can end worse than the stage-1 weights it started from
    (its one short epoch on the synthetic default); the export still holds stage 2's best, as the
    paper's final model is, so the summary says where the better stage-1 weights are."""
    lines = []
    for stage, r in results.items():
        if stage == "teacher":
            lines.append(f"teacher: {r.get('steps')} steps (segmentation; no depth validation)")
            continue
        best, metric = r.get("best_metric"), r.get("best_metric_name") or "abs_rel"
        if best is None:
            lines.append(f"{stage}: {r.get('steps')} steps, no validation {METRIC_NAMES[metric]}")
            continue
        line = f"{stage}: best validation {METRIC_NAMES[metric]} {best:.4f} (epoch {r.get('best_epoch')})"
        for key, what in (("untrained_val", "untrained"), ("constant_val", "constant prediction")):
            ref = (r.get(key) or {}).get(metric)
            if ref is not None:
                line += f"; {what} {ref:.4f}"
        lines.append(line)
    last = exported_stage(results)
    if last:
        lines.append(f"export: {workdir / 'export'} holds {last}/best")
        s1, s2 = (results.get(s, {}).get("best_metric") for s in ("stage1", "stage2"))
        if last == "stage2" and s1 is not None and s2 is not None and s1 < s2:
            lines.append(f"note: stage 1's best ({s1:.4f}) beat stage 2's ({s2:.4f}) on validation; "
                         f"its weights are in {workdir / 'stage1' / 'best'}")
    return lines
