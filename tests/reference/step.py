"""borejax's stage-2 train step written in PyTorch: the same networks, frames, losses and Adam.

What `borejax.steps.make_depth_step` computes with a teacher, in the order a PyTorch user would
write it: the frozen teacher encodes the target under `no_grad`; DepthNet runs on the target and
the references in one call (so BatchNorm sees the same (R+1)·B images as borejax's); PoseNet
runs on the 2R ordered pairs (target→ref_i, then ref_i→target) in one call; `total_loss`;
backward; Adam. `tools/bench.py torch` times it beside borejax's jitted step, and
tests/test_torchref_step.py checks that both give the same loss, gradient norm and updated
weights from the same start.
"""

from __future__ import annotations

import torch

from tests.reference import losses
from tests.reference.nets import MPVIT_TINY, MPVIT_TINY_MLP4, DepthNet, EncoderConfig, MPViT, PoseNet, normalize


class Stage2Step:
    """step(batch) -> metrics (floats). `batch`: NCHW tensors `tgt_img` (B, 3, H, W) in [0, 1],
    `ref_imgs` (B, R, 3, H, W), `K` (B, 3, 3), `pseudo_depth` (B, 1, H, W)."""

    def __init__(self, depth_net: DepthNet, pose_net: PoseNet, teacher: MPViT, lr: float = 1e-4,
                 betas: tuple[float, float] = (0.9, 0.999)):
        self.depth_net, self.pose_net, self.teacher = depth_net, pose_net, teacher
        for p in teacher.parameters():
            p.requires_grad_(False)
        self.params = [p for net in (depth_net, pose_net) for p in net.parameters()]
        # optax.adam's defaults (eps 1e-8, no eps inside the root) are torch's.
        self.optimizer = torch.optim.Adam(self.params, lr=lr, betas=betas, eps=1e-8)

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """The loss and its terms, with both networks in training mode (no update)."""
        self.depth_net.train()
        self.pose_net.train()
        self.teacher.eval()
        tgt, refs = batch["tgt_img"], batch["ref_imgs"]
        b, r = refs.shape[0], refs.shape[1]
        ref_list = [refs[:, i] for i in range(r)]
        with torch.no_grad():
            teacher_feats = self.teacher(normalize(tgt))
        depth, feats = self.depth_net(normalize(torch.cat([tgt] + ref_list)), return_features=True)
        depths = depth.split(b)
        tgt_rep = torch.cat([tgt] * r)
        all_refs = torch.cat(ref_list)
        pose = self.pose_net(normalize(torch.cat([tgt_rep, all_refs])), normalize(torch.cat([all_refs, tgt_rep])))
        pose = pose.split(b)  # 2R chunks: target→ref_0 .. ref_{R-1}, then ref_0→target ..
        loss, terms = losses.total_loss(
            tgt, ref_list, depths[0], list(depths[1:]), list(pose[:r]), list(pose[r:]), batch["K"],
            batch["pseudo_depth"], feats=[f[:b] for f in feats], teacher_feats=teacher_feats)
        return loss, terms

    def __call__(self, batch: dict) -> dict:
        loss, terms = self.forward(batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        with torch.no_grad():
            grad_norm = torch.sqrt(sum(torch.sum(p.grad * p.grad) for p in self.params if p.grad is not None))
        self.optimizer.step()
        return {"loss": loss.item(), "grad_norm": grad_norm.item(), **{k: v.item() for k, v in terms.items()}}


def build(height: int, width: int, batch: int, refs: int = 2, seed: int = 0, lr: float = 1e-4,
          encoder: EncoderConfig = MPVIT_TINY, teacher_encoder: EncoderConfig = MPVIT_TINY_MLP4):
    """Fresh networks (PyTorch's own initialisation, seeded), a teacher, the step and a random
    batch like `tools/benchlib/train.py`'s: (step, batch). `encoder` and `teacher_encoder`: the
    MPViT sizes of DepthNet and of the teacher (the official ones by default)."""
    torch.manual_seed(seed)
    depth_net, pose_net, teacher = DepthNet(encoder), PoseNet(), MPViT(teacher_encoder)
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[0.8 * width, 0, width / 2], [0, 0.8 * width, height / 2], [0, 0, 1]]).expand(batch, 3, 3)
    data = {
        "tgt_img": torch.rand(batch, 3, height, width, generator=g),
        "ref_imgs": torch.rand(batch, refs, 3, height, width, generator=g),
        "K": K.contiguous(),
        "pseudo_depth": 1 + 4 * torch.rand(batch, 1, height, width, generator=g),
    }
    return Stage2Step(depth_net, pose_net, teacher, lr=lr), data
