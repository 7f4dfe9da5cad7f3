"""Loop closure: place recognition with a bag of binary ORB words, and geometric verification by a robust
absolute pose (features lifted to 3D by the candidate's depth).

Place recognition (:class:`LoopDetector`, :meth:`LoopDetector.candidates`)
    Every keyframe is described by its ORB features (``cv2.ORB_create``: FAST corners, 256-bit rBRIEF
    descriptors, an 8-level pyramid). The global descriptor is a TF-IDF weighted **bag of binary words**
    (Gálvez-López & Tardós, "Bags of binary words for fast place recognition in image sequences", IEEE T-RO
    2012) over a flat vocabulary of ``vocabulary_size`` words learned **online** from the keyframes' own
    descriptors by k-majority clustering (k-means in Hamming space, each centre the bitwise majority of its
    members; Grana et al., 2013). The similarity of two keyframes is DBoW2's L1 score
    ``s(v, w) = 1 − ½ ‖v/‖v‖₁ − w/‖w‖₁‖₁`` in [0, 1].

    Why this and not a whole-image descriptor (gradient histograms on a grid): revisits seen 20–40° apart or
    shifted by a quarter of the image land different scene parts in different grid cells, which breaks a
    grid descriptor, while a bag of local features is invariant to where in the image a place appears, to
    in-plane rotation and (through the pyramid) to scale. The same ORB features then serve verification, so
    nothing is extracted twice, and no learned weights or downloaded vocabulary are needed (a vocabulary can
    be passed in, e.g. one trained on another sequence: :attr:`LoopDetector.vocabulary`). The vocabulary is
    (re)built from all keyframes when their descriptor count has grown by ``vocabulary_regrowth``× since the
    last build, and every keyframe is re-quantised then (cheap: a matrix product per keyframe).

    Candidates exclude the query itself, keyframes closer in time than ``min_time_gap_s``, closer in
    insertion order than ``min_keyframe_gap``, and keyframes linked to the query in the pose graph
    (:meth:`LoopDetector.link`).

Geometric verification (:meth:`LoopDetector.verify`)
    ORB matches query→candidate with Lowe's ratio test in both directions and a mutual-best (cross) check;
    candidate keypoints are lifted to 3D in the candidate's camera frame with its depth (``X = z K⁻¹ [u, v,
    1]ᵀ``; keypoints on invalid depth or on a depth discontinuity are dropped, which matters on data whose
    colour and depth cameras are not registered, e.g. 7-Scenes); the query camera's pose in the candidate
    frame comes from LO-RANSAC P3P + non-linear refinement (``pycolmap.estimate_and_refine_absolute_pose``,
    PINHOLE camera from K) or, when pycolmap cannot be imported, ``cv2.solvePnPRansac`` + ``cv2.solvePnPRefineLM``
    (the result's ``method`` says which). Accepted only with at least ``min_inliers`` inliers and an inlier
    ratio of at least ``min_inlier_ratio``.

    The information matrix of the result (over the twist ``(ρ [m], ω [rad])`` of a right perturbation of
    ``T_cand_query``, the convention of :mod:`blurbench.slam.posegraph`) is the inverse of
    ``(Jᵀ J / σ²)⁻¹ + diag(σ_t², σ_t², σ_t², σ_r², σ_r², σ_r²)``: the Gauss–Newton covariance of the
    reprojection model on the inliers (``σ`` = their RMS reprojection error, at least ``sigma_px_floor``)
    plus a model-error floor (``sigma_t_floor_m``, ``sigma_r_floor_rad``) for what the reprojection model
    does not see (depth noise, colour/depth misregistration, calibration) — without it a verification with 100
    inliers would claim sub-millimetre precision and a pose graph would trust it beyond reason.

Conventions: images sRGB ``uint8 [H, W, 3]`` (converted to grey for ORB); depth ``float32 [H', W']`` metres, 0 =
invalid (any size: keypoints are scaled to it; it must cover the same field of view as the colour image); ``K``
``[3, 3]`` intrinsics of the colour image in pixels, pixel centres at integer coordinates; poses
``T_a_b`` map points from frame ``b`` to frame ``a`` (OpenCV camera axes, metres).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import scipy.sparse as sp

from ..errors import ConfigError, DataFormatError
from ..geometry import invert_T, make_T

log = logging.getLogger(__name__)

try:  # optional: the robust absolute-pose estimator; OpenCV is the fallback
    import pycolmap  # type: ignore
    _PYCOLMAP_ERROR: str | None = None
except Exception as e:  # pragma: no cover - depends on the environment
    pycolmap = None
    _PYCOLMAP_ERROR = f"{type(e).__name__}: {e}"

from .config import LOOP_BACKENDS as BACKENDS, LoopConfig  # noqa: E402,F401  (defined there without OpenCV)


@dataclass
class KeyframeFeatures:
    """What the detector keeps of a keyframe (no images).

    kf_id: the caller's id; order: insertion index; timestamp_s: seconds; K ``[3, 3]``; image_size ``(W, H)``;
    keypoints ``[M, 2]`` float64 pixel coordinates (x right, y down; pixel centres at integers);
    descriptors ``[M, 32]`` uint8; points_cam ``[M, 3]`` float64 keypoints lifted to the keyframe's camera frame
    (metres; NaN where the depth is invalid or on a discontinuity); T_wc ``[4, 4]`` or None (the caller's
    estimate, informational); words ``[M]`` int64 word of each descriptor (-1 until a vocabulary exists).
    """

    kf_id: int
    order: int
    timestamp_s: float
    K: np.ndarray
    image_size: tuple[int, int]
    keypoints: np.ndarray
    descriptors: np.ndarray
    points_cam: np.ndarray
    T_wc: np.ndarray | None
    words: np.ndarray


@dataclass
class LoopCandidate:
    """A place-recognition hit: keyframe ``kf_id`` with bag-of-words similarity ``score`` (0..1) to the query."""

    kf_id: int
    score: float
    timestamp_s: float


@dataclass
class LoopResult:
    """A verified loop between ``query_id`` and ``candidate_id``.

    T_cand_query: ``[4, 4]`` pose of the query camera in the candidate camera frame (maps query-camera points
    to candidate-camera points; metres); num_matches: descriptor matches that had valid candidate depth;
    num_inliers / inlier_ratio: RANSAC inliers and their fraction of num_matches; information: ``[6, 6]`` over
    the twist ``(ρ, ω)`` of a right perturbation of ``T_cand_query`` (see the module docstring);
    reprojection_rms_px: RMS reprojection error of the inliers; method: ``"pycolmap"`` or
    ``"opencv (...)"`` saying why OpenCV was used; score: the bag-of-words similarity (NaN if unknown).
    """

    query_id: int
    candidate_id: int
    T_cand_query: np.ndarray
    num_matches: int
    num_inliers: int
    inlier_ratio: float
    information: np.ndarray
    reprojection_rms_px: float
    method: str
    score: float = float("nan")

    def edge(self) -> tuple[int, int, np.ndarray, np.ndarray, str]:
        """``(i, j, T_i_j, information, "loop")`` for :meth:`PoseGraph.add_edge` with ``i`` the candidate and
        ``j`` the query (ids as given to the detector; map them to graph nodes if they differ)."""
        return self.candidate_id, self.query_id, self.T_cand_query.copy(), self.information.copy(), "loop"


# ---------------------------------------------------------------------------------------------------------------------
# binary vocabulary


def _unpack_bits(desc: np.ndarray) -> np.ndarray:
    """``[M, 32]`` uint8 descriptors -> ``[M, 256]`` float32 bits (0/1)."""
    return np.unpackbits(np.ascontiguousarray(desc, dtype=np.uint8), axis=1).astype(np.float32)


def hamming_matrix(a_bits: np.ndarray, b_bits: np.ndarray) -> np.ndarray:
    """Hamming distances ``[M, K]`` between bit matrices ``[M, B]`` and ``[K, B]`` (float32 0/1):
    ``|a| + |b| − 2 a·b`` (exact in float32 for B ≤ 2²⁴)."""
    return a_bits.sum(1, keepdims=True) + b_bits.sum(1)[None, :] - 2.0 * (a_bits @ b_bits.T)


def _nearest(desc: np.ndarray, vocabulary: np.ndarray) -> np.ndarray:
    """Index ``[M]`` of the nearest row of ``vocabulary [K, 32]`` for each of ``desc [M, 32]`` (Hamming distance,
    OpenCV's SIMD popcount brute force; ties to the lowest index as in :func:`hamming_matrix` ``.argmin``)."""
    if len(desc) == 0:
        return np.zeros(0, np.int64)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING).match(np.ascontiguousarray(desc, np.uint8),
                                                     np.ascontiguousarray(vocabulary, np.uint8))
    out = np.empty(len(desc), np.int64)
    for m in matches:
        out[m.queryIdx] = m.trainIdx
    return out


def build_vocabulary(descriptors: np.ndarray, size: int, iterations: int = 10, seed: int = 0) -> np.ndarray:
    """A flat binary vocabulary ``[K, 32]`` uint8 (``K = min(size, distinct descriptors)``) by k-majority
    clustering of ``descriptors [M, 32]`` uint8: centres start as ``K`` distinct descriptors drawn at random,
    then alternate nearest-centre assignment (Hamming) and bitwise-majority centres (ties keep the old bit;
    an emptied word is re-seeded with the descriptor farthest from its centre). Deterministic for a seed."""
    desc = np.ascontiguousarray(descriptors, dtype=np.uint8)
    if desc.ndim != 2 or desc.shape[1] != 32:
        raise DataFormatError("<descriptors>", f"expected [M, 32] uint8 ORB descriptors, got shape {desc.shape}")
    uniq = np.unique(desc, axis=0)
    k = min(int(size), len(uniq))
    if k == 0:
        raise ConfigError("build_vocabulary: no descriptors")
    rng = np.random.default_rng(seed)
    centres = uniq[np.sort(rng.choice(len(uniq), k, replace=False))]
    bits = _unpack_bits(desc)
    for _ in range(iterations):
        assign = _nearest(desc, centres)
        counts = np.bincount(assign, minlength=k).astype(np.float32)
        onehot = sp.csr_matrix((np.ones(len(assign), np.float32), (assign, np.arange(len(assign)))),
                               shape=(k, len(assign)))
        sums = np.asarray(onehot @ bits)
        half = counts[:, None] / 2.0
        old = _unpack_bits(centres)
        new_bits = np.where(sums > half, 1.0, np.where(sums < half, 0.0, old))
        new = np.packbits(new_bits.astype(np.uint8), axis=1)
        empty = np.nonzero(counts == 0)[0]
        if len(empty):
            d = np.unpackbits(np.bitwise_xor(desc, new[assign]), axis=1).sum(1)
            far = np.argsort(-d, kind="stable")[:len(empty)]
            new[empty[:len(far)]] = desc[far]
        if np.array_equal(new, centres):
            break
        centres = new
    return centres


def quantize(descriptors: np.ndarray, vocabulary: np.ndarray) -> np.ndarray:
    """Word index ``[M]`` int64 (nearest vocabulary word in Hamming distance) of ``descriptors [M, 32]``."""
    return _nearest(descriptors, vocabulary)


# ---------------------------------------------------------------------------------------------------------------------
# features


def _as_gray(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8:
        raise DataFormatError("<rgb>", f"expected an sRGB uint8 image, got dtype {rgb.dtype}",
                              expected="[H, W, 3] uint8")
    if rgb.ndim == 2:
        return rgb
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise DataFormatError("<rgb>", f"expected [H, W, 3] uint8, got shape {rgb.shape}")
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def _lift(keypoints: np.ndarray, depth_m: np.ndarray | None, K: np.ndarray, image_size: tuple[int, int],
          cfg: LoopConfig) -> np.ndarray:
    """``[M, 3]`` camera-frame points for ``keypoints [M, 2]`` (NaN where no usable depth)."""
    out = np.full((len(keypoints), 3), np.nan)
    if depth_m is None or len(keypoints) == 0:
        return out
    D = np.asarray(depth_m, dtype=np.float32)
    if D.ndim != 2:
        raise DataFormatError("<depth_m>", f"expected [H, W] float32 metres, got shape {D.shape}")
    W, H = image_size
    sx, sy = D.shape[1] / W, D.shape[0] / H  # depth pixel = (colour pixel + 0.5) · s − 0.5
    u = np.clip(np.round((keypoints[:, 0] + 0.5) * sx - 0.5).astype(np.int64), 0, D.shape[1] - 1)
    v = np.clip(np.round((keypoints[:, 1] + 0.5) * sy - 0.5).astype(np.int64), 0, D.shape[0] - 1)
    valid = np.isfinite(D) & (D >= cfg.depth_min_m) & (D <= cfg.depth_max_m)
    z = np.where(valid, D, 0.0).astype(np.float32)
    ok = valid[v, u]
    if cfg.depth_edge_window > 1:
        k = np.ones((cfg.depth_edge_window, cfg.depth_edge_window), np.uint8)
        hi = cv2.dilate(z, k)
        lo = cv2.erode(np.where(valid, D, np.float32(1e9)).astype(np.float32), k)
        ok &= (hi[v, u] - lo[v, u]) <= cfg.depth_edge_rel * z[v, u]
    zz = z[v, u].astype(np.float64)
    Kinv = np.linalg.inv(K)
    rays = np.column_stack([keypoints, np.ones(len(keypoints))]) @ Kinv.T
    out[ok] = rays[ok] * zz[ok, None]
    return out


def _match(desc_q: np.ndarray, desc_c: np.ndarray, cfg: LoopConfig) -> np.ndarray:
    """``[P, 2]`` index pairs ``(query, candidate)``: ratio test (both directions) and mutual best."""
    if len(desc_q) < 2 or len(desc_c) < 2:
        return np.zeros((0, 2), np.int64)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    fwd = bf.knnMatch(desc_q, desc_c, k=2)
    bwd = bf.knnMatch(desc_c, desc_q, k=2)

    def good(ms) -> dict[int, int]:
        out = {}
        for m in ms:
            if len(m) == 2 and m[0].distance < cfg.ratio * m[1].distance and m[0].distance <= cfg.max_hamming:
                out[m[0].queryIdx] = m[0].trainIdx
        return out

    f, b = good(fwd), good(bwd)
    if cfg.cross_check:
        pairs = [(q, c) for q, c in f.items() if b.get(c) == q]
    else:
        pairs = list(f.items())
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


# ---------------------------------------------------------------------------------------------------------------------
# absolute pose


def _project(T_q_c: np.ndarray, X_c: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``[M, 2]`` of candidate-frame points ``X_c [M, 3]`` in the query camera, and their depths ``[M]``."""
    p = X_c @ T_q_c[:3, :3].T + T_q_c[:3, 3]
    z = p[:, 2]
    uv = np.column_stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]])
    return uv, z


def _pose_information(T_q_c: np.ndarray, X_c: np.ndarray, K: np.ndarray, sigma_px: float, cfg: LoopConfig
                      ) -> np.ndarray:
    """Information ``[6, 6]`` over the right-perturbation twist ``(ρ, ω)`` of ``T_cand_query`` (module docstring).

    With ``T_cand_query ← T_cand_query · exp(δ)`` the query-frame point moves as ``p ← exp(−δ) p``, so
    ``∂p/∂δ = [−I, [p]×]``; the pixel Jacobian is ``∂u/∂p = [[fx/z, 0, −fx x/z²], [0, fy/z, −fy y/z²]]``.
    """
    p = X_c @ T_q_c[:3, :3].T + T_q_c[:3, 3]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    fx, fy = K[0, 0], K[1, 1]
    Jp = np.zeros((len(p), 2, 3))
    Jp[:, 0, 0] = fx / z
    Jp[:, 0, 2] = -fx * x / z**2
    Jp[:, 1, 1] = fy / z
    Jp[:, 1, 2] = -fy * y / z**2
    Jd = np.zeros((len(p), 3, 6))
    Jd[:, :, :3] = -np.eye(3)
    Jd[:, 0, 4], Jd[:, 0, 5] = -z, y  # [p]x
    Jd[:, 1, 3], Jd[:, 1, 5] = z, -x
    Jd[:, 2, 3], Jd[:, 2, 4] = -y, x
    J = (Jp @ Jd).reshape(-1, 6)
    H = J.T @ J / sigma_px**2
    floor = np.diag([cfg.sigma_t_floor_m**2] * 3 + [cfg.sigma_r_floor_rad**2] * 3)
    try:
        cov = np.linalg.inv(H + 1e-12 * np.trace(H) * np.eye(6)) + floor
        info = np.linalg.inv(cov)
    except np.linalg.LinAlgError:  # pragma: no cover - degenerate geometry
        info = np.linalg.pinv(np.linalg.pinv(H) + floor)
    return 0.5 * (info + info.T)


def _pnp_pycolmap(uv: np.ndarray, X: np.ndarray, K: np.ndarray, size: tuple[int, int], cfg: LoopConfig):
    """``(T_q_c [4, 4], inlier mask [M])`` or None. COLMAP puts the centre of the top-left pixel at (0.5, 0.5),
    so points and principal point are shifted by +0.5."""
    cam = pycolmap.Camera(model="PINHOLE", width=int(size[0]), height=int(size[1]),
                          params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = float(cfg.ransac_max_error_px)
    est.ransac.confidence = float(cfg.ransac_confidence)
    est.ransac.random_seed = int(cfg.seed)
    ans = pycolmap.estimate_and_refine_absolute_pose(uv + 0.5, X, cam, est)
    if ans is None:
        return None
    M = np.asarray(ans["cam_from_world"].matrix(), dtype=np.float64)
    return make_T(M[:, :3], M[:, 3]), np.asarray(ans["inlier_mask"], dtype=bool)


def _pnp_opencv(uv: np.ndarray, X: np.ndarray, K: np.ndarray, cfg: LoopConfig):
    """``(T_q_c [4, 4], inlier mask [M])`` or None, by EPnP-RANSAC and Levenberg–Marquardt refinement."""
    cv2.setRNGSeed(int(cfg.seed))
    ok, rvec, tvec, inl = cv2.solvePnPRansac(X.astype(np.float64), uv.astype(np.float64), K, None,
                                             iterationsCount=2000, reprojectionError=float(cfg.ransac_max_error_px),
                                             confidence=float(cfg.ransac_confidence), flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < 4:
        return None
    mask = np.zeros(len(uv), bool)
    mask[inl.ravel()] = True
    rvec, tvec = cv2.solvePnPRefineLM(X[mask], uv[mask], K, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    T = make_T(R, tvec.ravel())
    err = np.linalg.norm(_project(T, X, K)[0] - uv, axis=1)  # re-classify with the refined pose
    _, z = _project(T, X, K)
    return T, (err <= cfg.ransac_max_error_px) & (z > 0)


# ---------------------------------------------------------------------------------------------------------------------
# the detector


class LoopDetector:
    """Keyframe database for loop closure: :meth:`add_keyframe`, :meth:`candidates`, :meth:`verify`, :meth:`detect`.

    ``cfg``: a :class:`LoopConfig` (or a dict of its fields); ``vocabulary``: an optional fixed ``[K, 32]`` uint8
    vocabulary (then it is never rebuilt).
    """

    def __init__(self, cfg: LoopConfig | dict[str, Any] | None = None, vocabulary: np.ndarray | None = None):
        if cfg is None:
            cfg = LoopConfig()
        elif isinstance(cfg, dict):
            cfg = LoopConfig(**cfg)
        self.cfg = cfg
        self.keyframes: dict[int, KeyframeFeatures] = {}
        self._links: dict[int, set[int]] = {}
        self._orb = cv2.ORB_create(nfeatures=cfg.orb_features, scaleFactor=cfg.orb_scale_factor,
                                   nlevels=cfg.orb_levels, fastThreshold=cfg.orb_fast_threshold)
        self._fixed_vocabulary = vocabulary is not None
        self._vocab: np.ndarray | None = None
        self._vocab_built_at = 0  # descriptor count at the last build
        if vocabulary is not None:
            voc = np.ascontiguousarray(vocabulary, dtype=np.uint8)
            if voc.ndim != 2 or voc.shape[1] != 32 or len(voc) < 2:
                raise ConfigError(f"LoopDetector: vocabulary must be [K >= 2, 32] uint8, got shape {voc.shape}")
            self._vocab = voc
        self.last_reason = ""
        if cfg.backend == "opencv" or pycolmap is None:
            self.method = ("opencv (backend='opencv')" if cfg.backend == "opencv" else
                           f"opencv (pycolmap not importable: {_PYCOLMAP_ERROR})")
            if cfg.backend == "auto" and pycolmap is None:
                log.warning("loop verification falls back to cv2.solvePnPRansac: %s", _PYCOLMAP_ERROR)
        else:
            self.method = "pycolmap"

    # -- database ------------------------------------------------------------------------------------------------------

    def add_keyframe(self, kf_id: int, timestamp_s: float, rgb: np.ndarray, depth_m: np.ndarray | None,
                     K: np.ndarray, T_wc: np.ndarray | None = None) -> KeyframeFeatures:
        """Describe and store a keyframe.

        kf_id: unique id (any int; e.g. the keyframe or frame index); timestamp_s: seconds; rgb: sRGB ``[H, W, 3]``
        uint8; depth_m: ``[H', W']`` float32 metres (0 = invalid) or None (then this keyframe can be a query but
        never a verified candidate); K: ``[3, 3]`` colour intrinsics; T_wc: the current pose estimate (stored,
        informational). Returns the stored :class:`KeyframeFeatures`.
        """
        kf_id = int(kf_id)
        if kf_id in self.keyframes:
            raise ConfigError(f"LoopDetector.add_keyframe: keyframe id {kf_id} already added")
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise DataFormatError("<K>", f"keyframe {kf_id}: expected a [3, 3] intrinsic matrix, got {K.shape}")
        gray = _as_gray(rgb)
        kps, desc = self._orb.detectAndCompute(gray, None)
        pts = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
        desc = np.zeros((0, 32), np.uint8) if desc is None else desc
        size = (gray.shape[1], gray.shape[0])
        feats = KeyframeFeatures(kf_id=kf_id, order=len(self.keyframes), timestamp_s=float(timestamp_s), K=K,
                                 image_size=size, keypoints=pts, descriptors=desc,
                                 points_cam=_lift(pts, depth_m, K, size, self.cfg),
                                 T_wc=None if T_wc is None else np.asarray(T_wc, dtype=np.float64).copy(),
                                 words=np.full(len(desc), -1, np.int64))
        if self._vocab is not None:
            feats.words = quantize(desc, self._vocab)
        self.keyframes[kf_id] = feats
        self._links.setdefault(kf_id, set())
        return feats

    def link(self, i: int, j: int) -> None:
        """Record that keyframes ``i`` and ``j`` are adjacent in the pose graph (an edge already joins them):
        neither is then a candidate of the other."""
        self._links.setdefault(int(i), set()).add(int(j))
        self._links.setdefault(int(j), set()).add(int(i))

    def __len__(self) -> int:
        return len(self.keyframes)

    @property
    def vocabulary(self) -> np.ndarray | None:
        """The current ``[K, 32]`` uint8 vocabulary (None until enough descriptors were seen)."""
        return None if self._vocab is None else self._vocab.copy()

    def _num_descriptors(self) -> int:
        return int(sum(len(f.descriptors) for f in self.keyframes.values()))

    def _ensure_vocabulary(self) -> bool:
        """(Re)build the vocabulary when needed; False when there are too few descriptors for one."""
        if self._fixed_vocabulary:
            return True
        n = self._num_descriptors()
        if n < 2:
            return False
        if self._vocab is not None and n < self.cfg.vocabulary_regrowth * self._vocab_built_at:
            return True
        all_desc = np.concatenate([f.descriptors for f in self.keyframes.values()])
        rng = np.random.default_rng(self.cfg.seed)
        if len(all_desc) > self.cfg.vocabulary_sample:
            all_desc = all_desc[rng.choice(len(all_desc), self.cfg.vocabulary_sample, replace=False)]
        self._vocab = build_vocabulary(all_desc, self.cfg.vocabulary_size, self.cfg.vocabulary_iterations,
                                       self.cfg.seed)
        self._vocab_built_at = n
        for f in self.keyframes.values():
            f.words = quantize(f.descriptors, self._vocab)
        log.debug("loop vocabulary: %d words from %d descriptors", len(self._vocab), len(all_desc))
        return True

    def _bow_vectors(self) -> tuple[list[int], np.ndarray]:
        """Keyframe ids and their L1-normalised TF-IDF vectors ``[N, K]``."""
        ids = list(self.keyframes)
        K = len(self._vocab)
        counts = np.zeros((len(ids), K))
        for r, kid in enumerate(ids):
            w = self.keyframes[kid].words
            counts[r] = np.bincount(w[w >= 0], minlength=K)
        n_with = (counts > 0).sum(0)
        idf = np.log(len(ids) / np.maximum(n_with, 1))
        tf = counts / np.maximum(counts.sum(1, keepdims=True), 1)
        v = tf * idf
        return ids, v / np.maximum(np.abs(v).sum(1, keepdims=True), 1e-300)

    def similarity(self, a: int, b: int) -> float:
        """DBoW2 L1 score (0..1) between keyframes ``a`` and ``b``."""
        if not self._ensure_vocabulary():
            return 0.0
        ids, V = self._bow_vectors()
        ia, ib = ids.index(int(a)), ids.index(int(b))
        return float(1.0 - 0.5 * np.abs(V[ia] - V[ib]).sum())

    # -- place recognition ---------------------------------------------------------------------------------------------

    def candidates(self, kf_id: int, max_candidates: int | None = None) -> list[LoopCandidate]:
        """Loop candidates of keyframe ``kf_id`` ranked by bag-of-words similarity (best first), at most
        ``max_candidates`` (default ``cfg.max_candidates``), excluding keyframes within ``min_time_gap_s`` or
        ``min_keyframe_gap`` of the query and those :meth:`link`-ed to it."""
        q = self._get(kf_id)
        if not self._ensure_vocabulary():
            return []
        ids, V = self._bow_vectors()
        scores = 1.0 - 0.5 * np.abs(V - V[ids.index(q.kf_id)]).sum(1)
        linked = self._links.get(q.kf_id, set())
        out = []
        for r, kid in enumerate(ids):
            f = self.keyframes[kid]
            if (kid == q.kf_id or kid in linked or abs(f.timestamp_s - q.timestamp_s) < self.cfg.min_time_gap_s
                    or abs(f.order - q.order) < self.cfg.min_keyframe_gap or scores[r] <= self.cfg.min_score):
                continue
            out.append(LoopCandidate(kid, float(scores[r]), f.timestamp_s))
        out.sort(key=lambda c: (-c.score, c.kf_id))
        return out[:self.cfg.max_candidates if max_candidates is None else int(max_candidates)]

    # -- verification --------------------------------------------------------------------------------------------------

    def verify(self, query: "int | LoopCandidate", candidate: "int | LoopCandidate") -> LoopResult | None:
        """Geometric verification of ``candidate`` as a revisit of ``query`` (keyframe ids, or the
        :class:`LoopCandidate` that :meth:`candidates` returned); a :class:`LoopResult` when accepted, else None
        (``self.last_reason`` says why)."""
        q, c = self._get(query), self._get(candidate)
        cfg = self.cfg
        pairs = _match(q.descriptors, c.descriptors, cfg)
        if len(pairs):
            pairs = pairs[np.all(np.isfinite(c.points_cam[pairs[:, 1]]), axis=1)]
        n = len(pairs)
        if n < max(cfg.min_matches, 4):
            return self._reject(f"{n} matches with candidate depth < min_matches={cfg.min_matches}")
        uv = q.keypoints[pairs[:, 0]]
        X = c.points_cam[pairs[:, 1]]
        if self.method == "pycolmap":
            ans = _pnp_pycolmap(uv, X, q.K, q.image_size, cfg)
        else:
            ans = _pnp_opencv(uv, X, q.K, cfg)
        if ans is None:
            return self._reject(f"absolute pose estimation failed on {n} matches ({self.method})")
        T_q_c, mask = ans
        ni = int(mask.sum())
        ratio = ni / n
        if ni < cfg.min_inliers or ratio < cfg.min_inlier_ratio:
            return self._reject(f"{ni} inliers of {n} matches (ratio {ratio:.2f}); need >= {cfg.min_inliers} and "
                                f">= {cfg.min_inlier_ratio:.2f}")
        proj, z = _project(T_q_c, X[mask], q.K)
        rms = float(np.sqrt(np.mean(np.sum((proj - uv[mask]) ** 2, axis=1))))
        info = _pose_information(T_q_c, X[mask], q.K, max(rms, cfg.sigma_px_floor), cfg)
        score = self.similarity(q.kf_id, c.kf_id) if self._vocab is not None else float("nan")
        self.last_reason = "accepted"
        return LoopResult(query_id=q.kf_id, candidate_id=c.kf_id, T_cand_query=invert_T(T_q_c), num_matches=n,
                          num_inliers=ni, inlier_ratio=ratio, information=info, reprojection_rms_px=rms,
                          method=self.method, score=score)

    def detect(self, kf_id: int) -> list[LoopResult]:
        """Verify the ranked :meth:`candidates` of ``kf_id``; the accepted loops, most inliers first."""
        out = []
        for cand in self.candidates(kf_id):
            res = self.verify(kf_id, cand.kf_id)
            if res is not None:
                res.score = cand.score
                out.append(res)
        out.sort(key=lambda r: -r.num_inliers)
        return out

    def _get(self, kf_id: "int | LoopCandidate") -> KeyframeFeatures:
        kid = getattr(kf_id, "kf_id", kf_id)  # a LoopCandidate stands for its keyframe
        try:
            return self.keyframes[int(kid)]
        except (KeyError, TypeError, ValueError):
            raise ConfigError(f"LoopDetector: keyframe {kf_id} was never added "
                              f"({len(self.keyframes)} keyframes known)") from None

    def _reject(self, reason: str) -> None:
        self.last_reason = reason
        return None


def pycolmap_available() -> bool:
    """True when pycolmap imported (verification then uses ``estimate_and_refine_absolute_pose``)."""
    return pycolmap is not None
