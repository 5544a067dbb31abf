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


class PointKinematics:
    """Fast path for the IK's inner loop: robot points and their Jacobian with a minimal op count.

    Compiled once from a ``KinematicTree`` and the point links: only the revolute frames are chained at
    run time (fixed frames in between are pre-multiplied into the next joint's offset, all joints' local
    transforms are built in one vectorised op); each point is stored in the frame of its nearest revolute
    ancestor ("anchor") as ``base + sum_k x_k dir_k`` over the prismatic joints in between (those
    transforms are pure translations along constant axes, so exactly affine in x). Requires that no
    revolute joint sits below a prismatic one (true for the Panda); ``supported`` says whether it applies.

    local_points: (N, 3) in their links' frames; point_frames: (N,) tree frame index of each point's link.
    """

    def __init__(self, tree: KinematicTree, local_points: torch.Tensor, point_frames: list[int]):
        self.tree = tree
        T64 = tree._offsets64
        parents = tree.parents
        jof = tree._joint_of_frame
        joints = tree.joints
        self.supported = True
        # revolute frames in topological order, with nearest revolute ancestor and composed static offset
        rev = [f for f in range(len(parents)) if f in jof and joints[jof[f]].kind == "revolute"]
        rev_pos = {f: i for i, f in enumerate(rev)}

        def chain_up(f):
            """(anchor rev index or -1, static 4x4 from anchor frame to frame f incl. f's own offset,
            list of (tree joint k, prefix 4x4 before its motion)) for a frame below any prismatic joints."""
            path = []
            g = f
            while g >= 0 and not (g != f and g in rev_pos):
                path.append(g)
                g = parents[g]
            anchor = rev_pos[g] if g >= 0 else -1
            M = torch.eye(4, dtype=torch.float64)
            pris = []
            for h in reversed(path):
                if h == f and h in rev_pos:
                    M = M @ T64[h]
                    continue
                M = M @ T64[h]
                if h in jof:
                    k = jof[h]
                    if joints[k].kind == "revolute":
                        self.supported = False
                    else:
                        pris.append((k, M.clone()))
            return anchor, M, pris  # anchor -1: the path includes the root frame's own offset

        self.rev_frames = rev
        self.rev_parent, offs, c1, c2, axes, rev_dof, rev_mult, rev_off = [], [], [], [], [], [], [], []
        for f in rev:
            anchor, M, pris = chain_up(f)
            if pris:
                self.supported = False
            j = joints[jof[f]]
            a = torch.tensor(j.axis, dtype=torch.float64)
            a = a / a.norm()
            K = torch.zeros(4, 4, dtype=torch.float64)
            K[0, 1], K[0, 2], K[1, 0], K[1, 2], K[2, 0], K[2, 1] = -a[2], a[1], a[2], -a[0], -a[1], a[0]
            self.rev_parent.append(anchor)
            offs.append(M), c1.append(M @ K), c2.append(M @ K @ K), axes.append(a)
            rev_dof.append(j.dof), rev_mult.append(j.multiplier), rev_off.append(j.offset)
        # points: anchor, base in anchor frame, prismatic directions in anchor frame
        P = local_points.double()
        N = P.shape[0]
        anchors = []
        pris_dofs = sorted({joints[k].dof for k in range(len(joints)) if joints[k].kind == "prismatic"})
        self.pris_dofs = pris_dofs
        base = torch.zeros(N, 3, dtype=torch.float64)
        dirs = torch.zeros(N, len(pris_dofs), 3, dtype=torch.float64)
        cache = {}
        for n in range(N):
            f = point_frames[n]
            if f not in cache:
                # a point on a revolute joint's own link rides in that joint's frame (after its motion)
                cache[f] = (rev_pos[f], torch.eye(4, dtype=torch.float64), []) if f in rev_pos else chain_up(f)
            anchor, M, pris = cache[f]
            anchors.append(anchor)
            pn = M[:3, :3] @ P[n] + M[:3, 3]
            for k, pre in pris:
                j = joints[k]
                d = pre[:3, :3] @ (torch.tensor(j.axis, dtype=torch.float64) / torch.tensor(j.axis, dtype=torch.float64).norm())
                pn = pn + j.offset * d
                dirs[n, pris_dofs.index(j.dof)] += j.multiplier * d
            base[n] = pn
        # contiguous slices of equal anchor
        self.slices = []
        start = 0
        for n in range(1, N + 1):
            if n == N or anchors[n] != anchors[start]:
                self.slices.append((slice(start, n), anchors[start]))
                start = n
        # which revolute joints move each point: anchor's revolute ancestors (incl. itself)
        Jr = len(rev)
        rev_anc = torch.zeros(Jr + 1, Jr, dtype=torch.bool)  # row Jr = root anchor
        for i in range(Jr):
            g = i
            while g >= 0:
                rev_anc[i, g] = True
                g = self.rev_parent[g]
        self._rev_mask64 = rev_anc[torch.tensor(anchors)]  # (N, Jr); anchor -1 -> last row (all False)
        self._anchor_of_point = anchors
        self._base64, self._dirs64 = base, dirs
        self._offs64, self._c164, self._c264 = torch.stack(offs), torch.stack(c1), torch.stack(c2)
        self._axes64 = torch.stack(axes)
        self._root64 = T64[0]
        self.rev_dof, self.rev_mult, self.rev_off = rev_dof, rev_mult, rev_off
        # dof order of the Jacobian columns: revolute joints then prismatic dofs; identity map if possible
        col_dofs = rev_dof + pris_dofs
        self._identity_map = col_dofs == list(range(tree.dof)) and all(m == 1.0 for m in rev_mult)
        cmap = torch.zeros(len(col_dofs), tree.dof, dtype=torch.float64)
        for c, d in enumerate(col_dofs):
            cmap[c, d] = rev_mult[c] if c < Jr else 1.0
        self._cmap64 = cmap
        self._compile_moments(point_frames)
        self.to(tree.device, tree.dtype)

    def to(self, device, dtype):
        kw = dict(device=device, dtype=dtype)
        self.offs, self.c1, self.c2 = self._offs64.to(**kw), self._c164.to(**kw), self._c264.to(**kw)
        self.axes = self._axes64.to(**kw)
        self.root = self._root64.to(**kw)
        self.base, self.dirs = self._base64.to(**kw), self._dirs64.to(**kw)
        self.rev_mask = self._rev_mask64.to(**kw)
        self.all_moved = bool(self._rev_mask64.all())
        self.cmap = self._cmap64.to(**kw)
        self._rev_dof_t = torch.tensor(self.rev_dof, dtype=torch.long, device=device)
        self._rev_mult_t = torch.tensor(self.rev_mult, **kw)
        self._rev_off_t = torch.tensor(self.rev_off, **kw)
        self._pris_dof_t = torch.tensor(self.pris_dofs, dtype=torch.long, device=device)
        self.W, self.lcount = self._W64.to(**kw), self._lcount64.to(**kw)
        self.lop = self._lop.to(device)
        self.ldirs, self.lmask = self._ldirs64.to(**kw), self._lmask64.to(**kw)
        self.eye3 = torch.eye(3, **kw)
        return self

    def rev_poses(self, q: torch.Tensor) -> list[torch.Tensor]:
        """World poses (B, 4, 4) of the revolute joint frames (after their motion)."""
        x = q[:, self._rev_dof_t] * self._rev_mult_t + self._rev_off_t  # (B, Jr)
        s = torch.sin(x)[:, :, None, None]
        omc = (1.0 - torch.cos(x))[:, :, None, None]
        local = self.offs + s * self.c1 + omc * self.c2  # (B, Jr, 4, 4)
        out = []
        for i, p in enumerate(self.rev_parent):
            L = local[:, i]  # a root-anchored joint's offset already includes the root frame's offset
            out.append(torch.matmul(out[p], L) if p >= 0 else L)
        return out

    def points(self, q: torch.Tensor, T: list[torch.Tensor] | None = None) -> torch.Tensor:
        """(B, N, 3) world points."""
        T = self.rev_poses(q) if T is None else T
        B = q.shape[0]
        if self.pris_dofs:
            xp = q[:, self._pris_dof_t]  # (B, P)
            pa = self.base + torch.einsum("bp,npc->bnc", xp, self.dirs)
        else:
            pa = self.base.expand(B, -1, -1)
        parts = []
        for sl, a in self.slices:
            if a < 0:  # root-anchored points are stored in the world frame already
                parts.append(pa[:, sl])
                continue
            A = T[a]
            parts.append(torch.matmul(pa[:, sl], A[:, :3, :3].transpose(1, 2)) + A[:, None, :3, 3])
        return parts[0] if len(parts) == 1 else torch.cat(parts, 1)

    def points_and_jacobian(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Points (B, N, 3) and Jacobian (B, N, dof, 3) (column d of point n is J[:, n, d])."""
        T = self.rev_poses(q)
        P = self.points(q, T)
        B, N = P.shape[:2]
        Tr = torch.stack(T, 1)  # (B, Jr, 4, 4)
        w = torch.matmul(Tr[:, :, :3, :3], self.axes[None, :, :, None]).squeeze(-1)  # (B, Jr, 3) world axes
        o = Tr[:, :, :3, 3]
        v = torch.linalg.cross(o, w)  # so that J = w x p + v = w x (p - o)
        Jr = torch.linalg.cross(w[:, None].expand(B, N, -1, -1), P[:, :, None].expand(-1, -1, w.shape[1], -1)) + v[:, None]
        if not self.all_moved:
            Jr = Jr * self.rev_mask[None, :, :, None]
        cols = [Jr]
        if self.pris_dofs:
            parts = []
            for sl, a in self.slices:
                if a < 0:
                    parts.append(self.dirs[sl].expand(B, -1, -1, -1))
                    continue
                parts.append(torch.einsum("bij,npj->bnpi", T[a][:, :3, :3], self.dirs[sl]))
            cols.append(parts[0] if len(parts) == 1 else torch.cat(parts, 1))
        J = torch.cat(cols, 2) if len(cols) > 1 else cols[0]
        if not self._identity_map:
            J = torch.einsum("bncx,cd->bndx", J, self.cmap)
        return P, J

    # ------------------------------------------------------------------ Gauss-Newton terms from moments
    def _compile_moments(self, point_frames: list[int]):
        """Per point link: one-hot W (N, L), counts, revolute mask (L, Jr), prismatic dirs (L, P, 3)."""
        N = len(point_frames)
        segs, start = [], 0
        for n in range(1, N + 1):
            if n == N or point_frames[n] != point_frames[start]:
                segs.append((start, n))
                start = n
        L = len(segs)
        W = torch.zeros(N, L, dtype=torch.float64)
        link_of_point = torch.zeros(N, dtype=torch.long)
        dirs = torch.zeros(L, len(self.pris_dofs), 3, dtype=torch.float64)
        mask = torch.zeros(L, len(self.rev_frames), dtype=torch.float64)
        anchors = []
        self.moments_ok = True
        for i, (a, b) in enumerate(segs):
            W[a:b, i] = 1.0
            link_of_point[a:b] = i
            d = self._dirs64[a:b]
            if not torch.allclose(d, d[:1].expand_as(d)):
                self.moments_ok = False
            dirs[i] = d[0]
            mask[i] = self._rev_mask64[a].double()
            anchors.append(self._anchor_of_point[a])
        self._W64, self._lop, self._ldirs64, self._lmask64, self._lanchors = W, link_of_point, dirs, mask, anchors
        self._lcount64 = W.sum(0)

    def gauss_newton_terms(self, q: torch.Tensor, target: torch.Tensor):
        """Residual r = target - p (B, N, 3), E = mean |r|^2 (B,), J^T J / N (B, dof, dof), J^T r / N (B, dof)
        without forming J: per link, with p' = p - c (c the link's point centroid), each column is a twist,
        J_k(p) = w_k x p' + v'_k (revolute: w = world axis, v' = (o - c) x w ... ; prismatic: w = 0, v' = axis),
        so sum_n J_k . J_l = w_k^T (tr(S) I - S) w_l + n v'_k . v'_l with S = sum p' p'^T, and
        sum_n J_k . r = w_k . sum p' x r + v'_k . sum r."""
        T = self.rev_poses(q)
        P = self.points(q, T)
        B, N = P.shape[:2]
        r = target - P
        E = (r * r).sum((1, 2)) / N
        W, n = self.W, self.lcount
        c = torch.matmul(P.transpose(1, 2), W).transpose(1, 2) / n[:, None]  # (B, L, 3) link centroids
        pc = P - c[:, self.lop]
        feats = torch.cat([(pc[:, :, :, None] * pc[:, :, None, :]).reshape(B, N, 9), torch.linalg.cross(pc, r), r], 2)
        sums = torch.matmul(feats.transpose(1, 2), W).transpose(1, 2)  # (B, L, 15): S (9), sum p' x r, sum r
        S = sums[..., :9].reshape(B, -1, 3, 3)
        A = S.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None] * self.eye3 - S  # (B, L, 3, 3)
        Tr = torch.stack(T, 1)
        w = torch.matmul(Tr[:, :, :3, :3], self.axes[:, :, None]).squeeze(-1)  # (B, Jr, 3)
        o = Tr[:, :, :3, 3]
        Lk = c.shape[1]
        wl = w[:, None].expand(B, Lk, -1, -1)
        m = self.lmask[None, :, :, None]
        # J = w x (p - o) = w x p' + (o - c) x w
        Om = wl * m
        Vm = torch.linalg.cross(o[:, None] - c[:, :, None], wl) * m  # (B, L, Jr, 3)
        if self.pris_dofs:
            R = torch.stack([T[a][:, :3, :3] if a >= 0 else self.eye3.expand(B, 3, 3) for a in self._lanchors], 1)
            u = torch.matmul(self.ldirs, R.transpose(-1, -2))  # (B, L, P, 3)
            Om = torch.cat([Om, torch.zeros_like(u)], 2)
            Vm = torch.cat([Vm, u], 2)
        if not self._identity_map:
            Om = torch.einsum("blcx,cd->bldx", Om, self.cmap)
            Vm = torch.einsum("blcx,cd->bldx", Vm, self.cmap)
        Y = torch.cat([Om, Vm], 3)  # (B, L, C, 6) twists (w, v') per link
        Z = torch.cat([torch.matmul(Om, A), Vm * n[:, None, None]], 3)  # M Y with M = diag(tr(S) I - S, n I)
        JtJ = torch.einsum("blcx,bldx->bcd", Z, Y)
        Jtr = torch.einsum("blcx,blx->bc", Y, sums[..., 9:])
        return r, E, JtJ / N, Jtr / N, (P, pc, Y)

    def retarget(self, aux, target: torch.Tensor):
        """(r, E, J^T r / N) for a new target at the same q, reusing ``aux`` from ``gauss_newton_terms``
        (J^T J does not depend on the target)."""
        P, pc, Y = aux
        B, N = P.shape[:2]
        r = target - P
        E = (r * r).sum((1, 2)) / N
        sums = torch.matmul(torch.cat([torch.linalg.cross(pc, r), r], 2).transpose(1, 2), self.W).transpose(1, 2)
        return r, E, torch.einsum("blcx,blx->bc", Y, sums) / N
