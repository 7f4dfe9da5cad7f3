"""The embedded demo scene (``--seq demo``): a procedurally built, textured RGB-D room seen along a real
hand-held camera path, rendered exactly at any instant.

Scene (world frame = the TUM motion-capture frame, z up, metres): a room (floor, four walls, ceiling),
a desk placed where the cameras of TUM fr1_desk look (the least-squares intersection of their optical
axes), and boxes and spheres standing on the desk and floor at different depths (real parallax).
Surfaces are textured with the photographs scikit-image ships (brick, gravel, grass, astronaut, coffee,
chelsea, rocket, camera, ...), shaded with a fixed Lambertian light (view independent, so colour is
consistent across frames).

Camera path: the TUM fr1_desk ground truth (CC BY 4.0, bundled in ``blurbench/data``), interpolated with
SLERP + linear at any time ``t`` — so sub-frames inside an exposure window are rendered exactly, and blur
on this scene is exact (the average of sub-frames in linear light).

Rendering: per-pixel ray casting in torch (CPU or CUDA), ``supersample × supersample`` samples per pixel
averaged in **linear** light; depth is the z-depth (metres along the optical axis) of the pixel-centre ray;
every pixel hits a surface (the room is closed), so depth is dense.
"""

from __future__ import annotations

import functools
import logging
import math
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..color import linear_to_srgb8, srgb8_to_linear
from ..geometry import interpolate_trajectory
from ..trajectory import Trajectory, read_tum_trajectory
from .base import Frame, Intrinsics, Sequence
from .registry import register_reader

log = logging.getLogger(__name__)

TRAJECTORY_FILE = "fr1_desk_groundtruth.txt"


@dataclass(frozen=True)
class DemoConfig:
    """Options of the demo scene (all overridable: ``open_sequence("demo", width=640, ...)``).

    width, height: image size in pixels; fps: frame rate in Hz; num_frames: number of frames (``None``:
    the whole 23 s path); start_s: offset of the first frame from the trajectory start, seconds;
    supersample: samples per pixel per axis; device: torch device for rendering.
    """

    width: int = 320
    height: int = 240
    fps: float = 30.0
    num_frames: int | None = 90
    start_s: float = 2.0
    supersample: int = 2
    device: str = "cpu"


@functools.cache
def demo_trajectory() -> Trajectory:
    """The bundled TUM fr1_desk ground truth (``T_wc``, 100 Hz)."""
    path = resources.files("blurbench").joinpath("data", TRAJECTORY_FILE)
    with resources.as_file(path) as p:
        return read_tum_trajectory(Path(p))


DEMO_FOCAL_PX = 525.0  # pixels at DEMO_FOCAL_WIDTH_PX wide: the Kinect / TUM "ROS default" focal length
DEMO_FOCAL_WIDTH_PX = 640.0


def demo_intrinsics(width: int, height: int) -> Intrinsics:
    """A Kinect-like pinhole (fx = fy = 525 px at 640 wide), principal point at the image centre, no distortion."""
    f = DEMO_FOCAL_PX * width / DEMO_FOCAL_WIDTH_PX
    return Intrinsics(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0, ())


# ----------------------------------------------------------------------------------------------------------
# Materials and geometry


@dataclass(frozen=True)
class Material:
    """``texture``: a scikit-image data name; ``tint``: linear RGB multiplier; ``tile_m``: size of one texture
    repeat in metres (mirrored repeat), or ``None`` to stretch the texture once over the face."""

    texture: str
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    tile_m: float | None = None


@dataclass(frozen=True)
class Box:
    """An axis-aligned box ``lo``..``hi`` (world metres). ``faces``: materials of the faces
    ``-x, +x, -y, +y, -z, +z``. ``inside``: the camera is inside (the room), so rays hit its far side."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    faces: tuple[int, int, int, int, int, int]
    inside: bool = False


@dataclass(frozen=True)
class Sphere:
    centre: tuple[float, float, float]
    radius: float
    material: int


MATERIALS: tuple[Material, ...] = (
    Material("brick", (0.85, 0.55, 0.42), tile_m=1.2),     # 0 walls
    Material("gravel", (0.75, 0.72, 0.65), tile_m=1.0),    # 1 floor
    Material("grass", (0.9, 0.9, 0.85), tile_m=1.5),       # 2 ceiling
    Material("brick", (0.55, 0.62, 0.8), tile_m=0.8),      # 3 desk sides
    Material("astronaut"),                                 # 4
    Material("coffee"),                                    # 5
    Material("chelsea"),                                   # 6
    Material("rocket"),                                    # 7
    Material("camera", (0.9, 0.8, 0.6)),                   # 8
    Material("coins", (0.7, 0.8, 0.9)),                    # 9
    Material("moon", (0.9, 0.9, 0.8), tile_m=0.6),         # 10 desk top
    Material("text", (0.95, 0.95, 0.9)),                   # 11
    Material("page", (1.0, 0.95, 0.85)),                   # 12
    Material("stereo_motorcycle"),                           # 13
    Material("hubble_deep_field"),                         # 14
    Material("retina"),                                    # 15
)


@dataclass(frozen=True)
class SceneLayout:
    boxes: tuple[Box, ...]
    spheres: tuple[Sphere, ...]
    look_at: tuple[float, float, float]


def _look_at_point(T_wc: np.ndarray) -> np.ndarray:
    """Least-squares point closest to all optical axes (``argmin_x Σ ||(I − d dᵀ)(x − p)||²``)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for T in T_wc[::10]:
        d = T[:3, 2]
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ T[:3, 3]
    return np.linalg.solve(A, b)


@functools.cache
def scene_layout() -> SceneLayout:
    """Build the room around the bundled trajectory (deterministic)."""
    T = demo_trajectory().T_wc
    P = T[:, :3, 3]
    c = _look_at_point(T)
    desk_h = 0.72
    desk_lo = (c[0] - 0.8, c[1] - 0.45, 0.0)
    desk_hi = (c[0] + 0.8, c[1] + 0.45, desk_h)
    lo = np.minimum(P.min(0), c) - 1.6
    hi = np.maximum(P.max(0), c) + 1.6
    room = Box((float(lo[0]), float(lo[1]), 0.0), (float(hi[0]), float(hi[1]), 2.9), (0, 0, 0, 0, 1, 2), inside=True)
    desk = Box(desk_lo, desk_hi, (3, 3, 3, 3, 3, 10))
    cx, cy = float(c[0]), float(c[1])
    z = desk_h
    objects = [
        Box((cx - 0.62, cy - 0.30, z), (cx - 0.30, cy - 0.02, z + 0.26), (4, 5, 6, 7, 4, 8)),
        Box((cx - 0.10, cy + 0.05, z), (cx + 0.22, cy + 0.35, z + 0.12), (5, 9, 11, 6, 5, 12)),
        Box((cx + 0.32, cy - 0.35, z), (cx + 0.58, cy - 0.12, z + 0.34), (7, 13, 8, 4, 7, 14)),
        Box((cx - 0.25, cy - 0.38, z), (cx - 0.05, cy - 0.18, z + 0.08), (12, 11, 12, 11, 12, 15)),
        Box((cx + 1.05, cy + 0.6, 0.0), (cx + 1.45, cy + 1.0, 1.1), (6, 13, 14, 5, 6, 9)),   # cabinet on the floor
        Box((cx - 1.5, cy + 0.7, 0.0), (cx - 1.1, cy + 1.3, 0.9), (13, 7, 4, 14, 13, 5)),
    ]
    spheres = [
        Sphere((cx + 0.05, cy - 0.18, z + 0.10), 0.10, 6),
        Sphere((cx + 0.45, cy + 0.22, z + 0.07), 0.07, 15),
        Sphere((cx - 0.9, cy - 0.9, 0.25), 0.25, 14),
    ]
    return SceneLayout((room, desk, *objects), tuple(spheres), (float(c[0]), float(c[1]), float(c[2])))


@functools.cache
def _texture_linear(name: str) -> np.ndarray:
    """``[3, H, W] float32`` linear-light texture from a scikit-image bundled photograph (read from disk, no download)."""
    import skimage.data

    img = getattr(skimage.data, name)()
    if isinstance(img, tuple):  # stereo_motorcycle returns (left, right, disparity)
        img = img[0]
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = img[:, :, :3]
    if img.dtype != np.uint8:
        img = np.clip(np.round(img.astype(np.float64) * (255.0 / max(float(img.max()), 1e-9))), 0, 255).astype(np.uint8)
    # textures larger than 512 px are reduced (area filter in linear light) to keep sampling alias-free
    lin = srgb8_to_linear(img)
    h, w = lin.shape[:2]
    s = max(h, w) / 512.0
    if s > 1.0:
        import cv2

        lin = cv2.resize(lin, (int(round(w / s)), int(round(h / s))), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(lin.transpose(2, 0, 1))


# ----------------------------------------------------------------------------------------------------------
# Ray casting


_RT = torch.float32  # ray-casting precision (sub-micrometre at room scale)


class DemoRenderer:
    """Renders the demo scene for any camera pose. ``render(T_wc) -> (rgb_linear [H, W, 3] float32,
    depth_m [H, W] float32)`` (numpy); ``render_torch`` keeps tensors on the device."""

    LIGHT_DIR = (0.35, -0.25, 0.90)

    def __init__(self, intrinsics: Intrinsics, supersample: int = 2, device: str | torch.device = "cpu"):
        self.K = intrinsics
        self.ss = int(supersample)
        self.device = torch.device(device)
        self.layout = scene_layout()
        self.textures = [torch.from_numpy(_texture_linear(m.texture)).to(self.device) * torch.tensor(
            m.tint, dtype=torch.float32, device=self.device)[:, None, None] for m in MATERIALS]
        light = torch.tensor(self.LIGHT_DIR, dtype=torch.float32, device=self.device)
        self.light = light / light.norm()
        self._dirs_cam = {n: self._camera_rays(n) for n in {1, self.ss}}

    def _camera_rays(self, ss: int) -> torch.Tensor:
        """``[ss*ss*H*W, 3]`` un-normalised camera-frame directions ``(x, y, 1)`` of the sample positions
        (sub-pixel offsets on a regular ``ss × ss`` grid centred on each pixel centre)."""
        k = self.K
        offs = (torch.arange(ss, dtype=torch.float64) + 0.5) / ss - 0.5
        ys, xs = torch.meshgrid(torch.arange(k.height, dtype=torch.float64), torch.arange(k.width, dtype=torch.float64),
                                indexing="ij")
        dirs = []
        for oy in offs:
            for ox in offs:
                x = (xs + ox - k.cx) / k.fx
                y = (ys + oy - k.cy) / k.fy
                dirs.append(torch.stack([x, y, torch.ones_like(x)], -1).reshape(-1, 3))
        return torch.cat(dirs, 0).to(device=self.device, dtype=_RT)

    def render(self, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rgb, depth = self.render_torch(T_wc)
        return rgb.cpu().numpy(), depth.cpu().numpy()

    @torch.no_grad()
    def render_torch(self, T_wc: np.ndarray, with_depth: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        H, W = self.K.height, self.K.width
        T = torch.as_tensor(np.asarray(T_wc), dtype=_RT, device=self.device)
        R, o = T[:3, :3], T[:3, 3]
        d = self._dirs_cam[self.ss] @ R.T
        rad = self._shade(o, d)
        n = self.ss * self.ss
        rgb = rad.reshape(n, H, W, 3).mean(0)
        depth = None
        if with_depth:
            d1 = self._dirs_cam[1] @ R.T
            t1, *_ = self._intersect(o, d1)
            depth = t1.reshape(H, W).float()  # t of an un-normalised (x, y, 1) ray is the z-depth
        return rgb, depth

    def _intersect(self, o: torch.Tensor, d: torch.Tensor):
        """Nearest hit per ray: ``t [N]`` (z-depth), material ``[N]`` long, uv ``[N, 2]``, normal ``[N, 3]``.

        Two passes: distances to every primitive first (cheap), then surface attributes only for the rays
        each primitive wins.
        """
        N = d.shape[0]
        dev = d.device
        eps = 1e-6
        dsafe = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
        inv = 1.0 / dsafe
        best_t = torch.full((N,), math.inf, dtype=_RT, device=dev)
        best_p = torch.full((N,), -1, dtype=torch.long, device=dev)
        best_ax = torch.zeros(N, dtype=torch.long, device=dev)
        boxes = self.layout.boxes
        for k, box in enumerate(boxes):
            lo = torch.tensor(box.lo, dtype=_RT, device=dev)
            hi = torch.tensor(box.hi, dtype=_RT, device=dev)
            t1 = (lo - o) * inv
            t2 = (hi - o) * inv
            if box.inside:
                t, ax = torch.maximum(t1, t2).min(1)
                hit = t > eps
            else:
                tnear, ax = torch.minimum(t1, t2).max(1)
                tfar = torch.maximum(t1, t2).min(1).values
                t = tnear
                hit = (tfar >= tnear) & (tnear > eps)
            closer = hit & (t < best_t)
            best_t = torch.where(closer, t, best_t)
            best_p = torch.where(closer, k, best_p)
            best_ax = torch.where(closer, ax, best_ax)
        a_all = (d * d).sum(1)
        for k, sph in enumerate(self.layout.spheres):
            c = torch.tensor(sph.centre, dtype=_RT, device=dev)
            oc = o - c
            b = 2.0 * (d @ oc)
            cc = float(oc @ oc) - sph.radius ** 2
            disc = b * b - 4 * a_all * cc
            t = (-b - torch.sqrt(torch.clamp(disc, min=0.0))) / (2 * a_all)
            closer = (disc > 0) & (t > eps) & (t < best_t)
            best_t = torch.where(closer, t, best_t)
            best_p = torch.where(closer, len(boxes) + k, best_p)

        best_m = torch.zeros(N, dtype=torch.long, device=dev)
        best_uv = torch.zeros(N, 2, dtype=_RT, device=dev)
        best_n = torch.zeros(N, 3, dtype=_RT, device=dev)
        tile_all = torch.tensor([m.tile_m or 0.0 for m in MATERIALS], dtype=_RT, device=dev)
        for k, box in enumerate(boxes):
            idx = (best_p == k).nonzero()[:, 0]
            if idx.numel() == 0:
                continue
            lo = torch.tensor(box.lo, dtype=_RT, device=dev)
            hi = torch.tensor(box.hi, dtype=_RT, device=dev)
            dd = d[idx]
            p = o + best_t[idx][:, None] * dd
            a = best_ax[idx]
            da = torch.gather(dd, 1, a[:, None])[:, 0]
            if box.inside:  # leaving through the face on the side d points to; normal faces inwards
                positive = da > 0
                sign = torch.where(positive, -1.0, 1.0)
            else:  # entering through the + face when d points along −axis
                positive = da < 0
                sign = torch.where(positive, 1.0, -1.0)
            face = 2 * a + positive.long()
            # face coordinates: walls (x/y faces) u horizontal, v = height (z); z faces u = x, v = y
            u_axis = torch.where(a == 0, 1, 0)
            v_axis = torch.where(a == 2, 1, 2)
            pu = torch.gather(p, 1, u_axis[:, None])[:, 0]
            pv = torch.gather(p, 1, v_axis[:, None])[:, 0]
            fmat = torch.tensor(box.faces, device=dev)[face]
            nrm = torch.zeros(len(idx), 3, dtype=_RT, device=dev)
            nrm.scatter_(1, a[:, None], sign[:, None].to(_RT))
            uv = torch.stack([(pu - lo[u_axis]) / (hi[u_axis] - lo[u_axis]),
                              1.0 - (pv - lo[v_axis]) / (hi[v_axis] - lo[v_axis])], 1)
            tile = tile_all[fmat]
            tiled = tile > 0
            if bool(tiled.any()):  # tiled materials are addressed in metres
                uv_m = torch.stack([pu, -pv], 1) / torch.where(tiled, tile, torch.ones_like(tile))[:, None]
                uv = torch.where(tiled[:, None], uv_m, uv)
            best_m[idx], best_uv[idx], best_n[idx] = fmat, uv, nrm
        for k, sph in enumerate(self.layout.spheres):
            idx = (best_p == len(boxes) + k).nonzero()[:, 0]
            if idx.numel() == 0:
                continue
            c = torch.tensor(sph.centre, dtype=_RT, device=dev)
            p = o + best_t[idx][:, None] * d[idx]
            nrm = (p - c) / sph.radius
            lon = torch.atan2(nrm[:, 1], nrm[:, 0])
            lat = torch.asin(torch.clamp(nrm[:, 2], -1.0, 1.0))
            best_m[idx] = sph.material
            best_uv[idx] = torch.stack([(lon + math.pi) / (2 * math.pi), 0.5 - lat / math.pi], 1)
            best_n[idx] = nrm
        return best_t, best_m, best_uv, best_n

    def _shade(self, o: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        t, mat, uv, nrm = self._intersect(o, d)
        out = torch.zeros(d.shape[0], 3, dtype=torch.float32, device=d.device)
        for m in torch.unique(mat).tolist():
            idx = (mat == m).nonzero()[:, 0]
            tex = self.textures[m]
            u = uv[idx].float()
            if MATERIALS[m].tile_m:
                u = 1.0 - torch.abs(torch.remainder(u, 2.0) - 1.0)  # mirrored repeat: seamless tiling
            grid = (u * 2.0 - 1.0)[None, None]  # [1, 1, n, 2] in [-1, 1] (x, y)
            col = F.grid_sample(tex[None], grid, mode="bilinear", padding_mode="border", align_corners=False)
            out[idx] = col[0, :, 0, :].T
        lam = torch.clamp(nrm.float() @ self.light, min=0.0)
        return out * (0.55 + 0.45 * lam)[:, None]


# ----------------------------------------------------------------------------------------------------------
# The sequence


class DemoSequence(Sequence):
    """The demo scene as a :class:`Sequence`; ``renderer`` renders any pose and ``pose_at(t)`` any instant,
    which makes blur synthesis on it exact."""

    def __init__(self, cfg: DemoConfig):
        traj = demo_trajectory()
        k = demo_intrinsics(cfg.width, cfg.height)
        self.config = cfg
        self.renderer = DemoRenderer(k, cfg.supersample, cfg.device)
        t0 = float(traj.timestamps_s[0]) + cfg.start_s
        t_end = float(traj.timestamps_s[-1])
        n_max = int(math.floor((t_end - t0) * cfg.fps)) + 1
        n = n_max if cfg.num_frames is None else min(int(cfg.num_frames), n_max)
        if n <= 0:
            raise ValueError(f"demo: start_s={cfg.start_s} leaves no frames on the {t_end - t0 + cfg.start_s:.1f} s path")
        times = np.round(t0 + np.arange(n) / cfg.fps, 6)  # microseconds: exact in the TUM text files
        poses = interpolate_trajectory(traj.timestamps_s, traj.T_wc, times)
        frames = []
        for i, (t, T) in enumerate(zip(times, poses)):
            frames.append(Frame(index=i, timestamp_s=float(t), intrinsics=k, name=f"{t:.6f}",
                                rgb_loader=functools.partial(self._rgb, T), depth_loader=functools.partial(self._depth, T),
                                T_wc=T, blur_label="sharp", blur_amount=0.0))
        super().__init__("demo", "demo", frames, None, dense_trajectory=traj,
                         meta={"scene": "procedural textured room (blurbench demo)",
                               "trajectory": "TUM fr1_desk ground truth (CC BY 4.0)", "fps": cfg.fps,
                               "supersample": cfg.supersample})
        self._cache: tuple[bytes, np.ndarray, np.ndarray] | None = None
        self._meter: DemoRenderer | None = None

    def render_at(self, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(rgb_linear [H, W, 3] float32, depth_m [H, W] float32)`` for pose ``T_wc`` (last result cached)."""
        key = np.asarray(T_wc, dtype=np.float64).tobytes()
        if self._cache is None or self._cache[0] != key:
            rgb, depth = self.renderer.render(T_wc)
            self._cache = (key, rgb, depth)
        return self._cache[1], self._cache[2]

    def metering_luminance(self, i: int, step: int = 4) -> float:
        """Mean linear luminance of frame ``i`` from a render ``step`` times smaller per axis (no supersampling):
        the exposure meter's reading without rendering the full frame."""
        from ..color import LUMA_WEIGHTS

        k = self.frames[i].intrinsics
        w, h = max(8, k.width // step), max(6, k.height // step)
        if self._meter is None or self._meter.K.width != w:
            self._meter = DemoRenderer(demo_intrinsics(w, h), 1, self.config.device)
        rgb, _ = self._meter.render_torch(self.frames[i].T_wc, with_depth=False)
        return float((rgb.double() @ torch.tensor(LUMA_WEIGHTS, dtype=torch.float64, device=rgb.device)).mean())

    def _rgb(self, T: np.ndarray) -> np.ndarray:
        return linear_to_srgb8(self.render_at(T)[0])

    def _depth(self, T: np.ndarray) -> np.ndarray:
        return self.render_at(T)[1].copy()


_SPEC = re.compile(r"^demo(?::(?P<w>\d+)x(?P<h>\d+))?(?:@(?P<fps>[\d.]+))?$")


def open_demo(spec: str = "demo", **options) -> DemoSequence:
    """``demo`` or ``demo:WIDTHxHEIGHT[@FPS]``; keyword options are :class:`DemoConfig` fields."""
    m = _SPEC.match(str(spec))
    if not m:
        raise ValueError(f"bad demo spec {spec!r}; expected demo or demo:WIDTHxHEIGHT[@FPS]")
    kw = {k: v for k, v in options.items() if k in DemoConfig.__dataclass_fields__}
    if m.group("w"):
        kw.setdefault("width", int(m.group("w")))
        kw.setdefault("height", int(m.group("h")))
    if m.group("fps"):
        kw.setdefault("fps", float(m.group("fps")))
    return DemoSequence(DemoConfig(**kw))


register_reader("demo", "the embedded procedural RGB-D demo scene (no download): demo[:WxH][@FPS]",
                lambda p: False, priority=-100)(open_demo)
