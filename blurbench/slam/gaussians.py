"""The SLAM map: a set of 3D Gaussians anchored to keyframes, with growth, pruning, deformation and PLY export.

Parameters (``N`` Gaussians, float32, one device; the tensors are the optimiser's leaves):

- ``means [N, 3]`` world positions (m); ``quats [N, 4]`` rotations in **(w, x, y, z)** order (the rasteriser's);
- ``log_scales [N, 3]`` (scale = ``exp``, m); ``opacity_logits [N]`` (opacity = sigmoid);
- ``colors [N, 3]`` sRGB-encoded colour in [0, 1] as the camera records it (no activation; clamped on render);
- ``anchor [N]`` int64: the keyframe whose depth created the Gaussian. Pose corrections of a keyframe move its
  Gaussians rigidly (:meth:`GaussianMap.apply_pose_corrections`). A keyframe's depth never changes after it is
  made (the observed depth, or the depth prior's once; no stage refines or rescales it), so the paper's depth
  deformation (Eq. update_gaussian) has nothing to follow here and is not implemented.

PLY export follows the layout of the original 3D Gaussian Splatting code that splat viewers read: ``x y z nx ny nz
f_dc_0..2 f_rest_0..44 opacity scale_0..2 rot_0..3`` (binary little-endian float32, ``f_dc = (rgb − 0.5)/C0`` with
``C0 = 0.28209479177387814`` the degree-0 SH constant, ``f_rest = 0``, opacity as a logit, log scales, quaternion
``w, x, y, z``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..io import atomic_path

SH_C0 = 0.28209479177387814
"""Degree-0 spherical-harmonic constant: colour = 0.5 + SH_C0 · f_dc."""

PARAM_NAMES = ("means", "quats", "log_scales", "opacity_logits", "colors")


from .config import GrowthConfig  # noqa: E402,F401  (defined there without torch, re-exported)


class GaussianMap:
    """Gaussian parameters as ``torch`` leaves plus their keyframe anchors. See the module docstring."""

    def __init__(self, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        z = torch.zeros
        self.means = z(0, 3, device=self.device)
        self.quats = z(0, 4, device=self.device)
        self.log_scales = z(0, 3, device=self.device)
        self.opacity_logits = z(0, device=self.device)
        self.colors = z(0, 3, device=self.device)
        self.anchor = torch.zeros(0, dtype=torch.int64, device=self.device)

    def __len__(self) -> int:
        return int(self.means.shape[0])

    # ------------------------------------------------------------------------------------------ parameters
    def params(self) -> dict[str, torch.Tensor]:
        return {n: getattr(self, n) for n in PARAM_NAMES}

    def set_params(self, params: dict[str, torch.Tensor]) -> None:
        for n in PARAM_NAMES:
            setattr(self, n, params[n].detach())

    def render_args(self) -> tuple[torch.Tensor, ...]:
        return tuple(getattr(self, n) for n in PARAM_NAMES)

    # ------------------------------------------------------------------------------------------ growth
    @torch.no_grad()
    def seed_mask(self, depth_obs: torch.Tensor, alpha_rendered: torch.Tensor | None,
                  depth_rendered: torch.Tensor | None, cfg: GrowthConfig) -> torch.Tensor:
        """``[H, W]`` bool: pixels with valid observed depth where the map needs new Gaussians (``alpha`` below
        ``cfg.alpha_below`` or the observation in front of the rendered surface); all valid pixels for an
        empty map. ``depth_rendered`` is the alpha-normalised rendered depth (m)."""
        valid = depth_obs > 0
        if alpha_rendered is None or len(self) == 0:
            return valid
        hole = alpha_rendered < cfg.alpha_below
        front = (depth_rendered > 0) & (depth_obs < depth_rendered - cfg.depth_error_m - 0.02 * depth_obs)
        return valid & (hole | front)

    @torch.no_grad()
    def add_from_rgbd(self, rgb: torch.Tensor, depth_m: torch.Tensor, K: torch.Tensor, T_wc: torch.Tensor,
                      keyframe_id: int, mask: torch.Tensor | None, cfg: GrowthConfig) -> int:
        """Seed Gaussians from an RGB-D frame: one per ``stride``-block pixel (its centre sample) where ``mask``
        (``[H, W]`` bool) holds and the depth is valid. ``rgb [H, W, 3]`` sRGB in [0, 1], ``depth_m [H, W]``,
        ``K [3, 3]`` at this resolution, ``T_wc [4, 4]`` camera-to-world. Returns the number added."""
        H, W = depth_m.shape
        s = max(1, int(cfg.stride))
        o = s // 2
        ys = torch.arange(o, H, s, device=depth_m.device)
        xs = torch.arange(o, W, s, device=depth_m.device)
        yy, xx = torch.meshgrid(ys, xs, indexing="ij")
        d = depth_m[yy, xx]
        keep = d > 0
        if mask is not None:
            keep &= mask[yy, xx]
        if not bool(keep.any()):
            return 0
        u, v, z = xx[keep].float(), yy[keep].float(), d[keep].float()
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        p_c = torch.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1)
        T = T_wc.to(p_c)
        p_w = p_c @ T[:3, :3].T + T[:3, 3]
        col = rgb[yy[keep], xx[keep]].float().clamp(0, 1)
        scale = (cfg.scale_factor * s * z / (0.5 * (fx + fy))).clamp_min(1e-4)
        n = p_w.shape[0]
        q = torch.zeros(n, 4, device=self.device)
        q[:, 0] = 1.0
        p = cfg.init_opacity
        self._append(p_w.to(self.device), q, torch.log(scale)[:, None].expand(n, 3).to(self.device).contiguous(),
                     torch.full((n,), float(np.log(p / (1 - p))), device=self.device), col.to(self.device),
                     torch.full((n,), int(keyframe_id), dtype=torch.int64, device=self.device))
        return n

    def _append(self, means, quats, log_scales, opac, colors, anchor) -> None:
        self.means = torch.cat([self.means.detach(), means])
        self.quats = torch.cat([self.quats.detach(), quats])
        self.log_scales = torch.cat([self.log_scales.detach(), log_scales])
        self.opacity_logits = torch.cat([self.opacity_logits.detach(), opac])
        self.colors = torch.cat([self.colors.detach(), colors])
        self.anchor = torch.cat([self.anchor, anchor])

    @torch.no_grad()
    def keep_only(self, keep: torch.Tensor) -> int:
        """Drop the Gaussians where ``keep [N]`` is False; returns how many were removed."""
        removed = int((~keep).sum())
        if removed:
            for n in PARAM_NAMES:
                setattr(self, n, getattr(self, n).detach()[keep])
            self.anchor = self.anchor[keep]
        return removed

    @torch.no_grad()
    def prune_mask(self, min_opacity: float = 0.005, max_scale_m: float = 0.5) -> torch.Tensor:
        """``[N]`` bool of Gaussians to keep: opacity ≥ ``min_opacity``, largest axis ≤ ``max_scale_m``, finite."""
        op = torch.sigmoid(self.opacity_logits)
        big = self.log_scales.max(-1).values > float(np.log(max_scale_m))
        finite = torch.isfinite(self.means).all(-1) & torch.isfinite(self.log_scales).all(-1)
        return (op >= min_opacity) & ~big & finite

    @torch.no_grad()
    def visible_mask(self, T_wc_list: list[np.ndarray], K: torch.Tensor, width: int, height: int,
                     near: float, far: float) -> torch.Tensor:
        """``[N]`` bool: Gaussians that may contribute to a render from any of the poses ``T_wc_list`` — the centre
        in front of the camera within ``[near, far]`` and within the image grown by the Gaussian's 3σ footprint
        (largest axis) plus 2 px. A superset of what the rasteriser draws, so rendering only these gives the same
        images."""
        n = len(self)
        vis = torch.zeros(n, dtype=torch.bool, device=self.device)
        if n == 0:
            return vis
        fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        s_max = torch.exp(self.log_scales.max(-1).values)
        for T_wc in T_wc_list:
            T_cw = torch.as_tensor(np.linalg.inv(np.asarray(T_wc, dtype=np.float64)), dtype=self.means.dtype,
                                   device=self.device)
            p = self.means @ T_cw[:3, :3].T + T_cw[:3, 3]
            z = p[:, 2]
            zc = z.clamp_min(1e-6)
            r = 3.0 * s_max * max(fx, fy) / zc + 2.0
            u = fx * p[:, 0] / zc + cx
            v = fy * p[:, 1] / zc + cy
            vis |= ((z > near - 3.0 * s_max) & (z < far + 3.0 * s_max) & (u > -r) & (u < width - 1 + r)
                    & (v > -r) & (v < height - 1 + r))
        return vis

    @torch.no_grad()
    def split_off(self, keep: torch.Tensor) -> dict[str, torch.Tensor]:
        """Keep the Gaussians where ``keep [N]`` holds and return the others (parameters and anchors) for
        :meth:`merge`."""
        rest = {n: getattr(self, n).detach()[~keep] for n in PARAM_NAMES}
        rest["anchor"] = self.anchor[~keep]
        for n in PARAM_NAMES:
            setattr(self, n, getattr(self, n).detach()[keep])
        self.anchor = self.anchor[keep]
        return rest

    @torch.no_grad()
    def merge(self, rest: dict[str, torch.Tensor]) -> None:
        """Append Gaussians returned by :meth:`split_off`."""
        self._append(*(rest[n] for n in PARAM_NAMES), rest["anchor"])

    # ------------------------------------------------------------------------------------------ deformation
    @torch.no_grad()
    def apply_pose_corrections(self, corrections: dict[int, np.ndarray]) -> int:
        """Move the Gaussians anchored to keyframe ``k`` rigidly by ``corrections[k]`` (``[4, 4]``
        ``T_wc_new · T_wc_old⁻¹``, world frame): ``μ' = R μ + t`` and ``q' = q_R ⊗ q``. Returns how many moved."""
        moved = 0
        for k, C in corrections.items():
            sel = self.anchor == int(k)
            if not bool(sel.any()):
                continue
            Ct = torch.as_tensor(C, dtype=self.means.dtype, device=self.device)
            self.means[sel] = self.means[sel] @ Ct[:3, :3].T + Ct[:3, 3]
            self.quats[sel] = quat_multiply_wxyz(rotmat_to_quat_wxyz(Ct[:3, :3])[None], self.quats[sel])
            moved += int(sel.sum())
        return moved

    # ------------------------------------------------------------------------------------------ state / files
    def state_dict(self) -> dict[str, torch.Tensor]:
        d = {n: getattr(self, n).detach().cpu() for n in PARAM_NAMES}
        d["anchor"] = self.anchor.cpu()
        return d

    @classmethod
    def from_state_dict(cls, d: dict[str, torch.Tensor], device: str | torch.device = "cpu") -> "GaussianMap":
        m = cls(device)
        for n in PARAM_NAMES:
            setattr(m, n, d[n].to(m.device).float())
        m.anchor = d["anchor"].to(m.device).long()
        return m

    def write_ply(self, path: str | Path) -> None:
        """Write the map as a standard 3DGS PLY (see the module docstring), atomically."""
        write_gaussian_ply(path, self.means.detach().cpu().numpy(), self.quats.detach().cpu().numpy(),
                           self.log_scales.detach().cpu().numpy(), self.opacity_logits.detach().cpu().numpy(),
                           self.colors.detach().cpu().numpy())


def quat_multiply_wxyz(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a ⊗ b`` of ``[..., 4]`` quaternions in (w, x, y, z) order."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], -1)


def rotmat_to_quat_wxyz(R: torch.Tensor) -> torch.Tensor:
    """``[3, 3]`` rotation -> unit quaternion ``[4]`` (w, x, y, z), w ≥ 0."""
    from ..geometry import rotmat_to_quat

    q = rotmat_to_quat(R.detach().cpu().double().numpy())  # TUM order (x, y, z, w)
    q = np.array([q[3], q[0], q[1], q[2]])
    if q[0] < 0:
        q = -q
    return torch.as_tensor(q, dtype=R.dtype, device=R.device)


PLY_PROPERTIES = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
                  + [f"f_rest_{i}" for i in range(45)]
                  + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def write_gaussian_ply(path: str | Path, means: np.ndarray, quats_wxyz: np.ndarray, log_scales: np.ndarray,
                       opacity_logits: np.ndarray, colors_rgb: np.ndarray) -> None:
    """Standard 3DGS binary PLY of ``N`` Gaussians (arrays ``[N,3]``, ``[N,4]``, ``[N,3]``, ``[N]``, ``[N,3]``)."""
    n = means.shape[0]
    data = np.zeros((n, len(PLY_PROPERTIES)), dtype="<f4")
    data[:, 0:3] = means
    data[:, 6:9] = (np.asarray(colors_rgb) - 0.5) / SH_C0
    data[:, 54] = opacity_logits
    data[:, 55:58] = log_scales
    q = np.asarray(quats_wxyz, dtype=np.float64)
    data[:, 58:62] = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property float {p}" for p in PLY_PROPERTIES] + ["end_header"]
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            f.write(data.tobytes())


def read_gaussian_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Read a PLY written by :func:`write_gaussian_ply` (or any binary little-endian float 3DGS PLY): returns
    ``means, quats (w,x,y,z), log_scales, opacity_logits, colors`` (colour from ``f_dc``)."""
    from ..errors import DataFormatError

    raw = Path(path).read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply") or end < 0:
        raise DataFormatError(path, "not a PLY file (no ply magic or end_header)")
    header = raw[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise DataFormatError(path, "unsupported PLY encoding", expected="format binary_little_endian 1.0")
    n = next(int(h.split()[2]) for h in header if h.startswith("element vertex"))
    props = [h.split()[2] for h in header if h.startswith("property float")]
    if len([h for h in header if h.startswith("property")]) != len(props):
        raise DataFormatError(path, "non-float vertex properties", expected="property float ... only")
    body = raw[end + len(b"end_header\n"):]
    if len(body) != 4 * n * len(props):
        raise DataFormatError(path, "truncated or oversized vertex data", expected=f"{n} vertices of {len(props)} floats")
    data = np.frombuffer(body, dtype="<f4").reshape(n, len(props))
    col = {p: i for i, p in enumerate(props)}

    def g(*names):
        return np.stack([data[:, col[x]] for x in names], 1)

    return dict(means=g("x", "y", "z"), quats=g("rot_0", "rot_1", "rot_2", "rot_3"),
                log_scales=g("scale_0", "scale_1", "scale_2"), opacity_logits=data[:, col["opacity"]].copy(),
                colors=0.5 + SH_C0 * g("f_dc_0", "f_dc_1", "f_dc_2"))
