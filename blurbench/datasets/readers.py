"""Every dataset family's reader, imported (and so registered with :func:`register_reader`) in one place.

Each family lives in its own module, which owns its detection, its reader and its layout check (``verify``, used
by ``datasets verify`` and after a download):

- ``tum``: ``tum`` [detection priority 50], TUM RGB-D (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``);
- ``sevenscenes``: ``7scenes`` [40], Microsoft 7-Scenes (``frame-XXXXXX.{color,depth,pose}``);
- ``replica``: ``replica`` and ``replica_blurry`` [40], NICE-SLAM's Replica renders and ReplicaBlurry;
- ``scannet``: ``scannet`` [40], ScanNet as exported by SensReader;
- ``llff``: ``llff`` [40], LLFF / Deblur-NeRF (``poses_bounds.npy`` + ``images*/``);
- ``raw``: ``raw`` [20], camera RAW files (rawpy / LibRaw);
- ``images``: ``images`` [10], a plain folder of images;
- ``video``: ``video`` [10], a video file (OpenCV).

(``demo``, the embedded scene, is in ``demo.py``.) Shared helpers (pose files, image headers, lazy loaders,
synthetic timestamps, the pieces of a layout check) are in ``common.py``. Every reader returns a lazy
:class:`~blurbench.datasets.base.Sequence`: opening a sequence reads only file names and the small text files
(poses, intrinsics); pixels are decoded when a frame's ``rgb()`` / ``depth_m()`` / ``sharp()`` is called.

The names below stay importable from here (``blurbench.datasets.readers``) for existing callers.
"""

from __future__ import annotations

# Import order = registration order, which breaks ties between detectors of equal priority.
from . import tum as _tum  # noqa: F401  (registers "tum")
from .common import (DEFAULT_FPS, GUESS_FOCAL_FACTOR, POSE_FORMAT, POSE_LAST_ROW_TOL, POSE_ORTHONORMAL_TOL,
                     MissingDependencyError, read_pose_file, read_pose_lines, synthetic_timestamp)
from .sevenscenes import (SEVEN_SCENES_CAMERA, SEVEN_SCENES_DEPTH_SCALE, SEVEN_SCENES_INVALID_DEPTH, is_7scenes,
                          read_7scenes, verify_7scenes)
from .replica import (REPLICA_CAMERA, REPLICA_DEPTH_SCALE, is_replica, is_replica_blurry, read_replica,
                      read_replica_blurry, verify_replica, verify_replica_blurry)
from .scannet import (SCANNET_COLOR_SIZE, SCANNET_DEPTH_SCALE, SCANNET_DEPTH_SIZE, is_scannet, read_scannet,
                      verify_scannet)
from .llff import is_llff, llff_to_opencv_c2w, read_llff, verify_llff
from .images import is_image_folder, read_image_folder
from .video import VIDEO_EXTENSIONS, VideoFrameSource, is_video, read_video
from .raw import RAW_COLOR_SPACES, RAW_EXTENSIONS, is_raw, read_raw

__all__ = [
    "DEFAULT_FPS", "GUESS_FOCAL_FACTOR", "POSE_FORMAT", "POSE_LAST_ROW_TOL", "POSE_ORTHONORMAL_TOL",
    "MissingDependencyError", "read_pose_file", "read_pose_lines", "synthetic_timestamp",
    "SEVEN_SCENES_CAMERA", "SEVEN_SCENES_DEPTH_SCALE", "SEVEN_SCENES_INVALID_DEPTH", "is_7scenes", "read_7scenes",
    "verify_7scenes",
    "REPLICA_CAMERA", "REPLICA_DEPTH_SCALE", "is_replica", "is_replica_blurry", "read_replica",
    "read_replica_blurry", "verify_replica", "verify_replica_blurry",
    "SCANNET_COLOR_SIZE", "SCANNET_DEPTH_SCALE", "SCANNET_DEPTH_SIZE", "is_scannet", "read_scannet",
    "verify_scannet",
    "is_llff", "llff_to_opencv_c2w", "read_llff", "verify_llff",
    "is_image_folder", "read_image_folder",
    "VIDEO_EXTENSIONS", "VideoFrameSource", "is_video", "read_video",
    "RAW_COLOR_SPACES", "RAW_EXTENSIONS", "is_raw", "read_raw",
]
