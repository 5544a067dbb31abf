"""Lean batched forward kinematics and point Jacobians for a URDF kinematic tree.

pytorch-kinematics parses the URDF once (joint origins, axes, types, limits); after that the tree is
evaluated here with a handful of torch ops per joint, which is several times cheaper per call than
``Chain.forward_kinematics`` for the small batches the IK runs on. Mimic joints (which
pytorch-kinematics does not apply) are folded in: every moving tree joint reads
``q[dof_index] * multiplier + offset``.

A revolute joint about unit axis ``a`` by angle ``x`` has local transform ``O @ M(x)`` with
``M = I + sin(x) K + (1 - cos(x)) K^2`` (Rodrigues, K the cross-product matrix of a, padded to 4x4), so
``O @ M = O + sin(x) (O K) + (1 - cos(x)) (O K^2)`` with the two products precomputed. A prismatic joint
gives ``O + x (O A)`` with ``A`` the 4x4 matrix holding ``a`` in its translation column.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class TreeJoint:
    """One moving joint of the tree (after parsing).

    frame: index of the child frame it moves; kind: "revolute" | "prismatic"; axis: (3,) in the child
    frame; dof: index into the actuated joint vector; multiplier, offset: mimic map (1, 0 if not a mimic).
    """

    name: str
    frame: int
    kind: str
    axis: tuple[float, float, float]
    dof: int
    multiplier: float = 1.0
    offset: float = 0.0


class KinematicTree:
    """Batched FK over all frames of a URDF tree.

    frame_names: frames in topological order (root first); parents: parent index per frame (-1 for the
    root); offsets: (F, 4, 4) static parent->child transform of each frame's joint; joints: the moving
    joints. ``forward(q (B, dof)) -> (B, F, 4, 4)`` world poses of every frame.
    """

    def __init__(self, frame_names, parents, offsets, joints: list[TreeJoint], dof: int, *, device="cpu", dtype=torch.float32):
        self.frame_names = list(frame_names)
        self.index = {n: i for i, n in enumerate(self.frame_names)}
        self.parents = list(parents)
        self.joints = list(joints)
        self.dof = dof
        self._offsets64 = torch.as_tensor(offsets, dtype=torch.float64)
        self._joint_of_frame = {j.frame: k for k, j in enumerate(self.joints)}
        # ancestry: moving joints whose motion moves frame f (joint k's child frame is f or an ancestor)
        F = len(self.frame_names)
        anc = torch.zeros(F, len(self.joints), dtype=torch.bool)
        for f in range(F):
            g = f
            while g >= 0:
                if g in self._joint_of_frame:
                    anc[f, self._joint_of_frame[g]] = True
                g = self.parents[g]
        self.ancestor = anc  # (F, J) bool
        self.to(device, dtype)

    def to(self, device=None, dtype=None):
        """Move constants to ``device`` / ``dtype`` (in place); returns self."""
        device = torch.device(device) if device is not None else getattr(self, "device", torch.device("cpu"))
        dtype = dtype or getattr(self, "dtype", torch.float32)
        self.device, self.dtype = device, dtype
        O = self._offsets64
        self.offsets = O.to(device=device, dtype=dtype)
        consts = []
        for j in self.joints:
            a = torch.tensor(j.axis, dtype=torch.float64)
            a = a / a.norm()
            Of = O[j.frame]
            if j.kind == "revolute":
                K = torch.zeros(4, 4, dtype=torch.float64)
                K[0, 1], K[0, 2], K[1, 0], K[1, 2], K[2, 0], K[2, 1] = -a[2], a[1], a[2], -a[0], -a[1], a[0]
                consts.append(((Of @ K).to(device=device, dtype=dtype), (Of @ K @ K).to(device=device, dtype=dtype)))
            else:
                A = torch.zeros(4, 4, dtype=torch.float64)
                A[:3, 3] = a
                consts.append(((Of @ A).to(device=device, dtype=dtype), None))
        self._consts = consts
        self.axes = torch.stack([torch.tensor(j.axis, dtype=torch.float64) / torch.tensor(j.axis, dtype=torch.float64).norm() for j in self.joints]).to(device=device, dtype=dtype) if self.joints else torch.zeros(0, 3, device=device, dtype=dtype)
        self._dof_idx = torch.tensor([j.dof for j in self.joints], dtype=torch.long, device=device)
        self._mult = torch.tensor([j.multiplier for j in self.joints], dtype=dtype, device=device)
        self._moff = torch.tensor([j.offset for j in self.joints], dtype=dtype, device=device)
        self.ancestor = self.ancestor.to(device)
        return self

    def joint_values(self, q: torch.Tensor) -> torch.Tensor:
        """(B, dof) actuated -> (B, J) values of every moving tree joint (mimic applied)."""
        return q[:, self._dof_idx] * self._mult + self._moff

    def forward(self, q: torch.Tensor, frames: list[int] | None = None) -> list[torch.Tensor]:
        """World pose (B, 4, 4) of each frame (list indexed by frame; None where not needed if ``frames``)."""
        B = q.shape[0]
        x = self.joint_values(q)
        need = None
        if frames is not None:
            need = set()
            for f in frames:
                g = f
                while g >= 0 and g not in need:
                    need.add(g)
                    g = self.parents[g]
        out: list[torch.Tensor | None] = [None] * len(self.frame_names)
        for f, p in enumerate(self.parents):
            if need is not None and f not in need:
                continue
            k = self._joint_of_frame.get(f)
            O = self.offsets[f]
            if k is None:
                local = O.expand(B, 4, 4)
            else:
                c1, c2 = self._consts[k]
                xk = x[:, k, None, None]
                if c2 is not None:
                    local = O + torch.sin(xk) * c1 + (1.0 - torch.cos(xk)) * c2
                else:
                    local = O + xk * c1
            out[f] = local if p < 0 else torch.matmul(out[p], local)
        return out
