"""Batched damped-least-squares IK on the point-matching objective.

Given target robot points (e.g. the model's predicted robot flow added to the current points), find joint
angles whose FK points match them: minimise ``E(q) = 1/N sum_i |p_i(q) - t_i|^2`` over all N_r points with
Levenberg-Marquardt steps ``(J^T J / N + lambda^2 I) dq = J^T r / N`` (J: analytic point Jacobian from
``RobotModel.points_and_jacobian``, r = t - p), adaptive lambda (shrunk after a step that lowers E,
grown and the step rejected otherwise), joint limits clamped every iteration, per-joint step clamp, early
stop per batch element. The finger joint is recovered from the finger points like any other joint.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from defwam.config import Config

WARM_STARTS = ("auto", "sequential", "parallel")


@dataclass
class IKConfig(Config):
    """Settings of ``DLSIK``.

    damping: initial lambda of the LM damping term lambda^2 I (same units as J^T J / N: m^2/rad^2).
    damping_up, damping_down: lambda multipliers after a rejected resp. accepted step.
    damping_min, damping_max: lambda range; an element whose lambda hits damping_max stops (stalled).
    max_iterations: iterations per horizon step (each costs one FK + Gauss-Newton terms).
    tolerance: metres; stop when the RMS (>= mean) point error is below this.
    rel_tolerance: stop when an unclamped step lowers the objective by less than this fraction of the
        mean squared point error, or when the linearised model predicts that it would (noise floor
        reached; the prediction saves one FK per step).
    max_step: radians (metres for the finger); the step is scaled so no joint moves more than this per
        iteration.
    warm_start: how the H horizon steps are started.
        "sequential": step h starts from step h-1's solution (step 0 from q_init), reusing its
        linearisation; 1-3 iterations per step since consecutive targets are close.
        "parallel": all H steps start from q_init and are solved as one batch of B*H.
        "auto" (default): "parallel" while B*H <= parallel_max_batch (there a batch of one is
        overhead-bound, so batching the H steps is nearly free: 3-4 ms instead of 8-12 ms for B = 1,
        H = 8 on one CPU core, same accuracy), else "sequential" (cheaper per element for large B).
    parallel_max_batch: the B*H threshold of "auto".
    posture_weight: rho in metres per radian; adds rho^2 |q_arm - rest_q|^2 to the objective. The 7-joint
        arm is redundant for a hand pose (1-D null space, the elbow); points cannot fix it, and without a
        preference it drifts over a long rollout (measured: q1, q3 reached +-2.6 rad within 300 control
        steps of a periodic path, then the IK hit the limits). rho = 1e-3 is ~100x weaker than the points
        in every constrained direction (bias far below the tolerance) but pulls the elbow home. 0 disables.
    rest_q: preferred posture (dof values; the finger entry is ignored); None -> the robot's home_q.
    Joint limits: every iterate is clamped, and joints on a limit that the step would push past it are
    taken out of that step (active set), so LM does not stall on a limit.
    """

    damping: float = 1e-2
    damping_up: float = 5.0
    damping_down: float = 0.3
    damping_min: float = 1e-5
    damping_max: float = 1e2
    max_iterations: int = 20
    tolerance: float = 1e-4
    rel_tolerance: float = 1e-2
    max_step: float = 0.3
    warm_start: str = "auto"
    parallel_max_batch: int = 64
    posture_weight: float = 1e-3
    rest_q: tuple[float, ...] | None = None

    def __post_init__(self):
        for name in ("damping", "damping_min", "damping_max", "tolerance", "max_step"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and v == v and v != float("inf")):
                raise ValueError(f"IKConfig.{name} must be a positive finite number, got {v!r}")
        if not self.damping_min <= self.damping <= self.damping_max:
            raise ValueError(f"IKConfig.damping must lie in [damping_min, damping_max], got {self.damping!r}")
        if not (isinstance(self.damping_up, (int, float)) and self.damping_up > 1):
            raise ValueError(f"IKConfig.damping_up must be > 1, got {self.damping_up!r}")
        if not (isinstance(self.damping_down, (int, float)) and 0 < self.damping_down < 1):
            raise ValueError(f"IKConfig.damping_down must be in (0, 1), got {self.damping_down!r}")
        if not (isinstance(self.max_iterations, int) and 1 <= self.max_iterations <= 10_000):
            raise ValueError(f"IKConfig.max_iterations must be an int in [1, 10000], got {self.max_iterations!r}")
        if not (isinstance(self.posture_weight, (int, float)) and 0 <= self.posture_weight < 1):
            raise ValueError(f"IKConfig.posture_weight must be in [0, 1), got {self.posture_weight!r}")
        if self.rest_q is not None:
            self.rest_q = tuple(float(v) for v in self.rest_q)
            if not all(v == v and abs(v) < 10 for v in self.rest_q):
                raise ValueError(f"IKConfig.rest_q must be finite joint values, got {self.rest_q!r}")
        if not (isinstance(self.rel_tolerance, (int, float)) and 0 <= self.rel_tolerance < 1):
            raise ValueError(f"IKConfig.rel_tolerance must be in [0, 1), got {self.rel_tolerance!r}")
        if not (isinstance(self.parallel_max_batch, int) and self.parallel_max_batch >= 1):
            raise ValueError(f"IKConfig.parallel_max_batch must be an int >= 1, got {self.parallel_max_batch!r}")
        if self.warm_start not in WARM_STARTS:
            raise ValueError(f"IKConfig.warm_start must be one of {WARM_STARTS}, got {self.warm_start!r}")


@dataclass
class IKResult:
    """IK output. q: (B, H, dof) joint angles; point_error: (B, H) mean L2 point error (metres);
    iterations: (B, H) long, LM iterations used per step; converged: (B, H) bool, error below tolerance."""

    q: torch.Tensor
    point_error: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor


class DLSIK:
    """Damped least-squares point IK for a ``RobotModel`` (see module docstring)."""

    def __init__(self, robot, cfg: IKConfig | None = None):
        self.robot = robot
        self.cfg = cfg or IKConfig()

    def solve(self, target_points, q_init) -> IKResult:
        """target_points: (B, H, N_r, 3), (B, N_r, 3) (-> H = 1) or (N_r, 3) (-> B = H = 1); q_init: (B, dof)
        or (dof,) (a single q_init is shared by all B) -> IKResult with q (B, H, dof)."""
        r = self.robot
        t = torch.as_tensor(target_points) if not isinstance(target_points, torch.Tensor) else target_points
        if t.dim() == 2:  # one unbatched target set (N_r, 3)
            t = t[None, None]
        elif t.dim() == 3:
            t = t[:, None]
        t = r.check_points(t, "target_points", lead=2)
        q0 = r.check_q(q_init, "q_init")
        B, H = t.shape[:2]
        if q0.shape[0] == 1 and B > 1:
            q0 = q0.expand(B, -1)
        if q0.shape[0] != B:
            raise ValueError(f"q_init batch {q0.shape[0]} does not match target_points batch {B}")
        with torch.no_grad():
            mode = self.cfg.warm_start
            if mode == "auto":
                mode = "parallel" if B * H <= self.cfg.parallel_max_batch else "sequential"
            if mode == "parallel" and H > 1:
                q, e, it, _ = self._solve_step(t.reshape(B * H, r.num_points, 3), q0.repeat_interleave(H, 0))
                q, e, it = q.reshape(B, H, -1), e.reshape(B, H), it.reshape(B, H)
            else:
                qs, es, its = [], [], []
                q, lin = q0, None
                for h in range(H):
                    q, e, it, lin = self._solve_step(t[:, h], q, lin)
                    qs.append(q), es.append(e), its.append(it)
                q, e, it = torch.stack(qs, 1), torch.stack(es, 1), torch.stack(its, 1)
        return IKResult(q=q, point_error=e, iterations=it, converged=e <= self.cfg.tolerance)

    def _solve_step(self, target: torch.Tensor, q0: torch.Tensor, lin=None):
        """One target set (B, N, 3) from q0 (B, dof) -> (q (B, dof), mean point error (B,), iterations (B,)).

        iterations counts the LM steps evaluated (each one FK + Gauss-Newton terms), not counting the
        evaluation at q0. lin: (JtJ, aux) of q0 from the previous horizon step (warm start): the
        linearisation at q0 is reused and only the target-dependent terms are recomputed. Returns also
        the final (JtJ, aux) for the next step."""
        cfg, r = self.cfg, self.robot
        B, N = target.shape[0], target.shape[1]
        dof = r.dof
        eye = torch.eye(dof, device=q0.device, dtype=q0.dtype)
        q = r.clamp(q0)
        if lin is not None:
            JtJ, aux = lin
            res, E, Jtr = r.retarget(aux, target)
        else:
            res, E, JtJ, Jtr, aux = r.gauss_newton_terms(q, target)
        rho2 = cfg.posture_weight**2
        w, rest = self._posture(q)
        if B == 1:
            return self._lm_single(target, q, res, E, JtJ, Jtr, aux, eye, rho2, w, rest)
        lam = torch.full((B,), cfg.damping, device=q.device, dtype=q.dtype)
        active = torch.ones(B, dtype=torch.bool, device=q.device)
        iters = torch.zeros(B, dtype=torch.long, device=q.device)
        tol2 = cfg.tolerance * cfg.tolerance
        Wd = rho2 * torch.diag(w)
        d = (rest - q) * w
        F = E + rho2 * (d * d).sum(1)
        for _ in range(cfg.max_iterations):
            # mean point error <= RMS error; the RMS test is cheaper and stricter
            active = active & (E > tol2)
            if not bool(active.any()):
                break
            g = Jtr + rho2 * d
            A = JtJ + Wd + (lam * lam)[:, None, None] * eye
            dq = self._bounded_step(A, g, q, eye)
            # the linear model predicts F(q + dq) = F - 2 dq.g + dq^T (JtJ + W) dq = F - (dq.g + lambda^2 |dq|^2)
            # (A dq = g): stop, without evaluating the step, where even the full step would gain less than
            # rel_tolerance of the POINT error E (noise floor reached; the posture term would mask it)
            pred = (dq * g).sum(1) + (lam * lam) * (dq * dq).sum(1)
            active = active & (pred > cfg.rel_tolerance * E)
            if not bool(active.any()):
                break
            scale = torch.clamp(cfg.max_step / dq.abs().amax(1).clamp_min(1e-12), max=1.0)
            q_try = r.clamp(q + dq * scale[:, None])
            res_t, E_t, JtJ_t, Jtr_t, aux_t = r.gauss_newton_terms(q_try, target)
            d_t = (rest - q_try) * w
            F_t = E_t + rho2 * (d_t * d_t).sum(1)
            accept = (F_t < F) & active
            small = accept & (scale >= 1.0) & ((F - F_t) <= cfg.rel_tolerance * E)  # a clamped step is no evidence
            q = torch.where(accept[:, None], q_try, q)
            d = torch.where(accept[:, None], d_t, d)
            res = torch.where(accept[:, None, None], res_t, res)
            JtJ = torch.where(accept[:, None, None], JtJ_t, JtJ)
            Jtr = torch.where(accept[:, None], Jtr_t, Jtr)
            E = torch.where(accept, E_t, E)
            F = torch.where(accept, F_t, F)
            aux = tuple(torch.where(accept.view(-1, *([1] * (a.dim() - 1))), at, a) for a, at in zip(aux, aux_t))
            lam = torch.where(accept, lam * cfg.damping_down, lam * cfg.damping_up).clamp(cfg.damping_min, cfg.damping_max)
            iters = iters + active.long()
            stalled = (~accept) & (lam >= cfg.damping_max)
            active = active & ~small & ~stalled
        return q, res.norm(dim=-1).mean(1), iters, (JtJ, aux)

    def _bounded_step(self, A: torch.Tensor, g: torch.Tensor, q: torch.Tensor, eye: torch.Tensor) -> torch.Tensor:
        """Solve A dq = g (B, dof), with joints that sit on a limit and would be pushed past it removed
        from the system (dq = 0 for them; up to two rounds of this active-set projection). Clamping such a
        step instead would leave a useless direction and make LM stall at the limit."""
        r = self.robot
        dq = torch.linalg.solve(A, g.unsqueeze(-1)).squeeze(-1)
        lo = q <= r.lower_eps
        hi = q >= r.upper_eps
        if not bool(torch.logical_or(lo, hi).any()):
            return dq
        free = torch.ones_like(q, dtype=torch.bool)
        for _ in range(2):
            blocked = free & ((lo & (dq < 0)) | (hi & (dq > 0)))
            if not bool(blocked.any()):
                break
            free = free & ~blocked
            f = free.to(q.dtype)
            Af = A * (f[:, :, None] * f[:, None, :]) + eye * (1.0 - f)[:, :, None]
            dq = torch.linalg.solve(Af, (g * f).unsqueeze(-1)).squeeze(-1)
        return dq

    def _posture(self, q: torch.Tensor):
        """(w (dof,) 1 for revolute arm joints / 0 for the finger, rest posture (dof,)) on q's device."""
        r = self.robot
        key = (q.device, q.dtype)
        if getattr(self, "_posture_key", None) != key:
            w = torch.ones(r.dof, device=q.device, dtype=q.dtype)
            if r.kind == "gripper":
                w[-1] = 0.0
            rest = r.home_q if self.cfg.rest_q is None else torch.tensor(self.cfg.rest_q)
            if rest.shape != (r.dof,):
                raise ValueError(f"IKConfig.rest_q must have {r.dof} values for this robot, got {tuple(rest.shape)}")
            self._posture_cache = (w, rest.to(device=q.device, dtype=q.dtype))
            self._posture_key = key
        return self._posture_cache

    def _lm_single(self, target, q, res, E, JtJ, Jtr, aux, eye, rho2, w, rest):
        """The same LM loop for B = 1 with Python scalars for the bookkeeping (the control-step case:
        a batch of one is overhead-bound, and this avoids ~20 tiny tensor ops per iteration)."""
        cfg, r = self.cfg, self.robot
        lam = cfg.damping
        E_f = float(E)
        tol2 = cfg.tolerance * cfg.tolerance
        Wd = rho2 * torch.diag(w)
        d = (rest - q) * w
        F_f = E_f + rho2 * float((d * d).sum())
        it = 0
        for _ in range(cfg.max_iterations):
            if E_f <= tol2:
                break
            g = Jtr + rho2 * d
            dq = self._bounded_step(JtJ + Wd + (lam * lam) * eye, g, q, eye)
            pred = float((dq * g).sum() + (lam * lam) * (dq * dq).sum())
            if pred <= cfg.rel_tolerance * E_f:
                break
            big = float(dq.abs().max())
            scale = min(1.0, cfg.max_step / max(big, 1e-12))
            q_try = r.clamp(q + dq * scale)
            res_t, E_t, JtJ_t, Jtr_t, aux_t = r.gauss_newton_terms(q_try, target)
            d_t = (rest - q_try) * w
            E_t = float(E_t)
            F_t = E_t + rho2 * float((d_t * d_t).sum())
            it += 1
            if F_t < F_f:
                small = scale >= 1.0 and (F_f - F_t) <= cfg.rel_tolerance * E_f
                q, d, res, JtJ, Jtr, aux, E_f, F_f = q_try, d_t, res_t, JtJ_t, Jtr_t, aux_t, E_t, F_t
                lam = max(lam * cfg.damping_down, cfg.damping_min)
                if small:
                    break
            else:
                lam = min(lam * cfg.damping_up, cfg.damping_max)
                if lam >= cfg.damping_max:
                    break
        iters = torch.full((1,), it, dtype=torch.long, device=q.device)
        return q, res.norm(dim=-1).mean(1), iters, (JtJ, aux)
