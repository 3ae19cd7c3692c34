"""Robot arms as batched kinematic chains (pytorch-kinematics) built from pybullet_data URDFs.

Two robots are provided:

* :func:`panda` — Franka Emika Panda, 7 revolute arm joints + 2 prismatic finger joints
  (DoF 0..6 are the arm, 7..8 the hand);
* :func:`kuka` — KUKA LBR iiwa, 7 revolute joints (the thesis' arm type).

All computations are float64 and batched over any leading shape: ``q`` has shape ``(..., n)``.
Positions are in metres in the *world* frame, i.e. after the robot's base transform (set with
:meth:`Robot.at`), so that several arms placed in one scene share one frame.

The geometric Jacobian is assembled from the link frames of one forward pass (``a_j × (p − p_j)``
for revolute joints, ``a_j`` for prismatic ones), and inverse kinematics is damped least squares
(Levenberg–Marquardt style, ``Δq = Jᵀ (J Jᵀ + λ² I)⁻¹ e``) with joint-limit clamping and an
optional null-space pull towards a rest configuration, run for all targets at once.
"""

from __future__ import annotations

import contextlib
import io
import math
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import torch

from pgm.errors import DataError, InfeasibleError

DTYPE = torch.float64

__all__ = ["Robot", "IKResult", "panda", "kuka", "pose_matrix", "rotation_down", "urdf_path"]


def urdf_path(relative: str) -> str:
    """Absolute path of a URDF shipped in ``pybullet_data`` (e.g. ``franka_panda/panda.urdf``)."""
    import pybullet_data

    return str(Path(pybullet_data.getDataPath()) / relative)


def pose_matrix(position=(0.0, 0.0, 0.0), yaw: float = 0.0) -> torch.Tensor:
    """A ``(4, 4)`` float64 homogeneous transform: rotation ``yaw`` (rad) about z, then translation."""
    c, s = math.cos(yaw), math.sin(yaw)
    m = torch.eye(4, dtype=DTYPE)
    m[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=DTYPE)
    m[:3, 3] = torch.as_tensor(position, dtype=DTYPE)
    return m


def rotation_down(yaw: float = 0.0) -> torch.Tensor:
    """Gripper orientation pointing straight down (tool z axis = −world z), rotated ``yaw`` about z.

    Returns a ``(3, 3)`` float64 rotation matrix (columns are the tool axes in the world frame).
    """
    c, s = math.cos(yaw), math.sin(yaw)
    # x_tool = (c, s, 0), z_tool = (0, 0, -1), y_tool = z × x
    x = torch.tensor([c, s, 0.0], dtype=DTYPE)
    z = torch.tensor([0.0, 0.0, -1.0], dtype=DTYPE)
    y = torch.linalg.cross(z, x)
    return torch.stack([x, y, z], dim=-1)


@dataclass(frozen=True)
class _Joint:
    name: str
    kind: str  # "revolute" | "prismatic"
    axis: tuple[float, float, float]
    link: str  # child link whose frame carries the joint


@dataclass(frozen=True)
class IKResult:
    """Result of :meth:`Robot.ik` for a batch of targets.

    Attributes: ``q (..., n)`` joint configurations, ``position_error (...,)`` in metres,
    ``rotation_error (...,)`` in radians (0 when no orientation was asked for),
    ``converged (...,)`` bool, ``iterations`` (int).
    """

    q: torch.Tensor
    position_error: torch.Tensor
    rotation_error: torch.Tensor
    converged: torch.Tensor
    iterations: int


#: intra-op threads for kinematics and the collision model.  Their work is many small,
#: memory-bound tensor operations, which one thread runs fastest: extra threads cost more in
#: hand-offs than they gain, and on a machine shared with other jobs they wait for cores (batched
#: FK of 4,096 Panda configurations ran 4x slower with 2 threads than with 1 under load).  The
#: setting is chosen here, not inherited from the caller.
THREADS = 1


@contextlib.contextmanager
def _few_threads(batch: int = 0):
    """Run kinematics with :data:`THREADS` intra-op threads (whatever the caller's setting;
    restored afterwards).  ``batch`` is accepted for compatibility and ignored."""
    old = torch.get_num_threads()
    if old == THREADS:
        yield
        return
    torch.set_num_threads(THREADS)
    try:
        yield
    finally:
        torch.set_num_threads(old)


class _FK:
    """Forward kinematics of a chain as a few tensor operations per frame.

    For frame ``f`` with parent ``p``: ``T_f = T_p · S_f · J_f(q)``, with ``S_f`` the frame's
    constant offset (from the URDF) and ``J_f`` its joint's motion.  Rotations ``(B, 3, 3)`` and
    translations ``(B, 3)`` are kept apart; the product of a batch of rotations with a constant
    3x3 matrix is one ``(3B, 3) @ (3, 3)`` matrix product (batched 4x4 products are far slower on
    a CPU, one tiny kernel per matrix), and a revolute joint about the unit axis ``a`` is
    Rodrigues' formula ``M (cI + s[a]x + (1 - c) a aᵀ)`` with ``M = R_p S_f``: three constant
    products and a weighted sum."""

    def __init__(self, chain):
        S = chain._static_offsets.to(DTYPE)
        self.n_frames = S.shape[0]
        self.names = [chain.idx_to_frame[i] for i in range(self.n_frames)]
        self.index = {n: i for i, n in enumerate(self.names)}
        parent = chain._direct_parent_idx.tolist()
        kind = chain.joint_type_indices.tolist()
        dof = chain._joint_indices_clamped.tolist()
        axes = chain.axes.to(DTYPE)
        order = [int(i) for lvl in chain._bfs_levels for i in lvl.tolist()]
        self.steps = []
        for f in order:
            R0, t0 = S[f, :3, :3].contiguous(), S[f, :3, 3].contiguous()
            k = ("fixed", "revolute", "prismatic")[kind[f]]
            step = {"f": f, "parent": parent[f], "kind": k, "R0": R0, "t0": t0, "dof": dof[f]}
            if k != "fixed":
                a = axes[dof[f]]
                a = a / a.norm()
                K = torch.tensor([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]], dtype=DTYPE)
                step.update(a=a, K=R0 @ K, A=R0 @ torch.outer(a, a), Ra=R0 @ a)
            self.steps.append(step)

    def __call__(self, q: torch.Tensor, base: torch.Tensor, frames) -> torch.Tensor:
        """``(B, len(frames), 4, 4)`` world poses for ``q (B, n)`` and base pose ``(4, 4)``."""
        B = q.shape[0]
        want = set(frames)
        R: dict[int, torch.Tensor] = {}
        t: dict[int, torch.Tensor] = {}
        Rb = base[:3, :3].to(DTYPE).expand(B, 3, 3)
        tb = base[:3, 3].to(DTYPE).expand(B, 3)
        for st in self.steps:
            f, par = st["f"], st["parent"]
            Rp, tp = (Rb, tb) if par < 0 else (R[par], t[par])
            flat = Rp.reshape(B * 3, 3)
            tf = tp + (flat @ st["t0"]).reshape(B, 3)
            k = st["kind"]
            if k == "revolute":
                th = q[:, st["dof"]]
                c = torch.cos(th)[:, None, None]
                s = torch.sin(th)[:, None, None]
                M = (flat @ st["R0"]).reshape(B, 3, 3)
                MK = (flat @ st["K"]).reshape(B, 3, 3)
                MA = (flat @ st["A"]).reshape(B, 3, 3)
                Rf = c * M + s * MK + (1.0 - c) * MA
            else:
                Rf = (flat @ st["R0"]).reshape(B, 3, 3)
                if k == "prismatic":
                    tf = tf + q[:, st["dof"], None] * (flat @ st["Ra"]).reshape(B, 3)
            R[f], t[f] = Rf, tf
        out = torch.zeros(B, len(frames), 4, 4, dtype=DTYPE)
        idx = [self.index[n] for n in frames]
        out[:, :, :3, :3] = torch.stack([R[i] for i in idx], 1)
        out[:, :, :3, 3] = torch.stack([t[i] for i in idx], 1)
        out[:, :, 3, 3] = 1.0
        return out


def _build_chain(path: str):
    import pytorch_kinematics as pk

    data = Path(path).read_bytes()
    # the URDF parser reports unknown tags (<material>, <contact>) on stdout/stderr; keep the
    # CLI's stdout clean.
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        chain = pk.build_chain_from_urdf(data)
    return chain.to(dtype=DTYPE)


@dataclass(frozen=True, eq=False)
class Robot:
    """A fixed-base arm: kinematic chain, joint limits and a world pose of its base.

    Use :func:`panda` or :func:`kuka` to build one and :meth:`at` to place it.  Immutable:
    :meth:`at` returns a new robot sharing the chain.

    Attributes
    ----------
    name: ``"panda"`` or ``"kuka"``.
    urdf: path of the URDF file (also loaded by :mod:`sim.scenes` into pybullet).
    joint_names: the ``n`` movable joints in DoF order.
    lower, upper: ``(n,)`` joint limits (rad or m).
    link_names: all links, in the chain's order (root first).
    ee_link: the end-effector link used by :meth:`fk`, :meth:`jacobian` and :meth:`ik`.
    arm_dofs, hand_dofs: DoF indices of the arm and of the gripper.
    rest: ``(n,)`` a comfortable configuration (start of IK, null-space target).
    base: ``(4, 4)`` world pose of the base link.
    """

    name: str
    urdf: str
    chain: object = field(repr=False)
    joint_names: tuple[str, ...]
    lower: torch.Tensor = field(repr=False)
    upper: torch.Tensor = field(repr=False)
    link_names: tuple[str, ...]
    ee_link: str
    arm_dofs: tuple[int, ...]
    hand_dofs: tuple[int, ...]
    rest: torch.Tensor = field(repr=False)
    base: torch.Tensor = field(repr=False)
    _joints: tuple[_Joint, ...] = field(repr=False)
    _ancestors: dict = field(repr=False)  # link -> tuple of dof indices on its path from the root
    _fk: object = field(repr=False, default=None)  # the chain's _FK (built by _make)

    # ------------------------------------------------------------------ basics
    @property
    def n_dof(self) -> int:
        return len(self.joint_names)

    def at(self, position=(0.0, 0.0, 0.0), yaw: float = 0.0) -> "Robot":
        """The same robot with its base at ``position`` (m), rotated ``yaw`` (rad) about z."""
        return replace(self, base=pose_matrix(position, yaw))

    def _check_q(self, q) -> torch.Tensor:
        q = torch.as_tensor(q, dtype=DTYPE)
        if q.ndim == 0 or q.shape[-1] != self.n_dof:
            raise DataError(f"{self.name}: expected joint vectors with {self.n_dof} entries, got shape {tuple(q.shape)}")
        if not torch.isfinite(q).all():
            raise DataError(f"{self.name}: joint configuration contains NaN or inf")
        return q

    def clamp(self, q: torch.Tensor) -> torch.Tensor:
        """Clamp ``q (..., n)`` into the joint limits."""
        return torch.maximum(torch.minimum(q, self.upper), self.lower)

    # ------------------------------------------------------------------ kinematics
    def link_poses(self, q, links=None) -> torch.Tensor:
        """World poses of links: ``(..., L, 4, 4)`` for ``q (..., n)``.

        ``links`` is a sequence of link names (default: all of :attr:`link_names`).  One batched
        forward pass of the whole tree.
        """
        links = self.link_names if links is None else tuple(links)
        bad = [name for name in links if name not in self._fk.index]
        if bad:
            raise DataError(f"{self.name}: unknown link(s) {bad}; links are {list(self.link_names)}")
        with _few_threads():
            q = self._check_q(q)
            batch = q.shape[:-1]
            mats = self._fk(q.reshape(-1, self.n_dof), self.base, links)  # (N, L, 4, 4)
            return mats.reshape(*batch, len(links), 4, 4)

    def fk(self, q, link: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Forward kinematics of one link (default the end effector).

        Returns ``(position (..., 3), rotation (..., 3, 3))`` in the world frame.
        """
        m = self.link_poses(q, (link or self.ee_link,))[..., 0, :, :]
        return m[..., :3, 3], m[..., :3, :3]

    def link_positions(self, q, links=None) -> torch.Tensor:
        """Origins of link frames, ``(..., L, 3)``."""
        return self.link_poses(q, links)[..., :3, 3]

    def _jacobian_from_poses(self, poses: torch.Tensor, link: str) -> torch.Tensor:
        # poses: (..., n_joints + 1, 4, 4): the joint frames in DoF order, then the target link
        p = poses[..., -1, :3, 3]
        cols = []
        zero = torch.zeros_like(p)
        ancestors = self._ancestors[link]
        for j, joint in enumerate(self._joints):
            if j not in ancestors:
                cols.append(torch.cat([zero, zero], dim=-1))
                continue
            axis = poses[..., j, :3, :3] @ torch.tensor(joint.axis, dtype=DTYPE)
            if joint.kind == "revolute":
                cols.append(torch.cat([torch.linalg.cross(axis, p - poses[..., j, :3, 3]), axis], dim=-1))
            else:
                cols.append(torch.cat([axis, zero], dim=-1))
        return torch.stack(cols, dim=-1)  # (..., 6, n)

    def jacobian(self, q, link: str | None = None) -> torch.Tensor:
        """Geometric Jacobian ``(..., 6, n)`` of a link (rows: linear velocity, angular velocity),
        in the world frame, for ``q (..., n)``."""
        link = link or self.ee_link
        names = tuple(j.link for j in self._joints) + (link,)
        return self._jacobian_from_poses(self.link_poses(q, names), link)

    def _fk_and_jacobian(self, q, link):
        names = tuple(j.link for j in self._joints) + (link,)
        poses = self.link_poses(q, names)
        return poses[..., -1, :3, 3], poses[..., -1, :3, :3], self._jacobian_from_poses(poses, link)

    # ------------------------------------------------------------------ inverse kinematics
    def ik(self, target_pos, target_rot=None, q0=None, *, dofs=None, link: str | None = None,
           max_iter: int = 200, damping: float = 1e-3, tol: float = 1e-5, rot_tol: float = 1e-4,
           max_step: float = 0.3, nullspace_gain: float = 0.1, check: bool = True) -> IKResult:
        """Damped least-squares inverse kinematics, batched over targets.

        Parameters
        ----------
        target_pos: ``(..., 3)`` world positions of ``link`` (default the end effector).
        target_rot: optional ``(..., 3, 3)`` or ``(3, 3)`` orientation; then the 6-D pose is solved.
        q0: ``(..., n)`` or ``(n,)`` start configuration (default :attr:`rest`).
        dofs: which DoFs may move (default :attr:`arm_dofs`); the others keep their ``q0`` value.
        damping: λ of ``Δq = Jᵀ (J Jᵀ + λ² I)⁻¹ e``; ``max_step`` caps ``|Δq|`` per iteration.
        nullspace_gain: pull towards :attr:`rest` in the null space of the task Jacobian.
        tol, rot_tol: convergence thresholds in metres and radians.
        check: raise :class:`~pgm.errors.InfeasibleError` if any target is not reached.

        Returns an :class:`IKResult`; joint limits always hold (every step is clamped).
        """
        target_pos = torch.as_tensor(target_pos, dtype=DTYPE)
        if target_pos.shape[-1:] != (3,) or not torch.isfinite(target_pos).all():
            raise DataError(f"ik: target positions must be finite (..., 3), got shape {tuple(target_pos.shape)}")
        with _few_threads(target_pos[..., 0].numel()):
            return self._ik(target_pos, target_rot, q0, dofs, link or self.ee_link, max_iter, damping, tol,
                            rot_tol, max_step, nullspace_gain, check)

    def _ik(self, target_pos, target_rot, q0, dofs, link, max_iter, damping, tol, rot_tol, max_step,
            nullspace_gain, check) -> IKResult:
        batch = target_pos.shape[:-1]
        if target_rot is not None:
            target_rot = torch.as_tensor(target_rot, dtype=DTYPE).expand(*batch, 3, 3)
        q = self.rest if q0 is None else self._check_q(q0)
        q = self.clamp(q.expand(*batch, self.n_dof).clone())
        dofs = list(self.arm_dofs if dofs is None else dofs)
        free = torch.zeros(self.n_dof, dtype=torch.bool)
        free[dofs] = True
        rest = self.rest[dofs]
        rows = 6 if target_rot is not None else 3
        eye_rows = torch.eye(rows, dtype=DTYPE)
        eye_dofs = torch.eye(len(dofs), dtype=DTYPE)
        it = 0
        for it in range(1, max_iter + 1):
            pos, rot, jac = self._fk_and_jacobian(q, link)
            err = target_pos - pos
            pos_err = err.norm(dim=-1)
            if target_rot is not None:
                # orientation error ½ Σ_i r_i × r_i^d (small-angle rotation vector)
                rerr = 0.5 * torch.linalg.cross(rot, target_rot, dim=-2).sum(-1)
                err = torch.cat([err, rerr], dim=-1)
                rot_err = _rotation_angle(rot, target_rot)
            else:
                rot_err = torch.zeros_like(pos_err)
            done = (pos_err < tol) & (rot_err < rot_tol)
            if bool(done.all()):
                break
            J = jac[..., :rows, :][..., dofs]  # (..., rows, k)
            JT = J.transpose(-1, -2)
            # A = J Jᵀ + λ² I is symmetric positive definite: Cholesky solves (much faster than LU
            # for many tiny batched systems)
            chol = torch.linalg.cholesky(J @ JT + damping**2 * eye_rows)
            dq = JT @ torch.cholesky_solve(err.unsqueeze(-1), chol)  # (..., k, 1)
            if nullspace_gain:
                null = eye_dofs - JT @ torch.cholesky_solve(J, chol)
                dq = dq + nullspace_gain * null @ (rest - q[..., dofs]).unsqueeze(-1)
            dq = dq.squeeze(-1)
            scale = (max_step / dq.abs().amax(-1, keepdim=True).clamp_min(1e-300)).clamp(max=1.0)
            dq = torch.where(done.unsqueeze(-1), torch.zeros_like(dq), dq * scale)
            q_new = q.clone()
            q_new[..., dofs] = q[..., dofs] + dq
            q = self.clamp(q_new)
        pos, rot = self.fk(q, link)
        pos_err = (target_pos - pos).norm(dim=-1)
        rot_err = _rotation_angle(rot, target_rot) if target_rot is not None else torch.zeros_like(pos_err)
        converged = (pos_err < max(tol, 1e-4) * 10) & (rot_err < rot_tol * 10)
        if check and not bool(converged.all()):
            bad = int((~converged).sum())
            raise InfeasibleError(
                f"{self.name}: inverse kinematics failed for {bad} of {converged.numel()} target(s) "
                f"(worst position error {float(pos_err.max()):.4f} m, rotation error {float(rot_err.max()):.4f} rad)")
        return IKResult(q=q, position_error=pos_err, rotation_error=rot_err, converged=converged, iterations=it)


def _rotation_angle(R: torch.Tensor, Rd: torch.Tensor) -> torch.Tensor:
    """Angle (rad) of the rotation between ``R`` and ``Rd`` (both ``(..., 3, 3)``).

    Uses ``‖R − Rd‖_F = 2√2 sin(θ/2)``, which stays accurate for small angles (``arccos`` of the
    trace does not, by about sqrt(machine precision) of the matrices' orthonormality)."""
    s = ((R - Rd).flatten(-2).norm(dim=-1) / (2 * math.sqrt(2))).clamp(max=1.0)
    return 2 * torch.arcsin(s)


def _movable_joints(chain) -> tuple[list[_Joint], dict]:
    """Walk the chain's frame tree: movable joints in the chain's DoF order, and per link the
    DoF indices on its path from the root."""
    order = chain.get_joint_parameter_names()
    index = {name: i for i, name in enumerate(order)}
    joints: dict[str, _Joint] = {}
    ancestors: dict[str, tuple[int, ...]] = {}

    def walk(frame, path):
        j = frame.joint
        if j.joint_type in ("revolute", "prismatic", "continuous"):
            kind = "prismatic" if j.joint_type == "prismatic" else "revolute"
            joints[j.name] = _Joint(j.name, kind, tuple(float(a) for a in j.axis), frame.name)
            path = path + (index[j.name],)
        ancestors[frame.name] = path
        for child in frame.children:
            walk(child, path)

    walk(chain._root, ())
    return [joints[name] for name in order], ancestors


def _make(name, urdf_rel, ee_link, arm_dofs, hand_dofs, rest):
    path = urdf_path(urdf_rel)
    chain = _build_chain(path)
    joints, ancestors = _movable_joints(chain)
    low, high = chain.get_joint_limits()
    return Robot(
        name=name, urdf=path, chain=chain,
        joint_names=tuple(j.name for j in joints),
        lower=torch.tensor(low, dtype=DTYPE), upper=torch.tensor(high, dtype=DTYPE),
        link_names=tuple(chain.get_link_names()), ee_link=ee_link,
        arm_dofs=tuple(arm_dofs), hand_dofs=tuple(hand_dofs),
        rest=torch.tensor(rest, dtype=DTYPE), base=torch.eye(4, dtype=DTYPE),
        _joints=tuple(joints), _ancestors=ancestors, _fk=_FK(chain),
    )


@lru_cache(maxsize=None)
def _panda() -> Robot:
    return _make("panda", "franka_panda/panda.urdf", "panda_grasptarget", range(7), (7, 8),
                 [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, math.pi / 4, 0.04, 0.04])


@lru_cache(maxsize=None)
def _kuka() -> Robot:
    return _make("kuka", "kuka_iiwa/model.urdf", "lbr_iiwa_link_7", range(7), (),
                 [0.0, 0.5, 0.0, -1.2, 0.0, 0.9, 0.0])


def panda() -> Robot:
    """Franka Panda from ``pybullet_data/franka_panda/panda.urdf`` (9 DoF: 7 arm + 2 fingers).

    The end effector is ``panda_grasptarget`` (between the fingertips).  Base at the origin;
    place it with :meth:`Robot.at`.
    """
    return _panda()


def kuka() -> Robot:
    """KUKA LBR iiwa from ``pybullet_data/kuka_iiwa/model.urdf`` (7 DoF); end effector
    ``lbr_iiwa_link_7``.  Base at the origin; place it with :meth:`Robot.at`."""
    return _kuka()
