"""Named sequences: name -> dataset, official download location, expected content, and where it lives.

The data root is, in order: the ``--data-root`` option (``data_root=`` argument), the environment
variable ``BLURBENCH_DATA``, then the user cache directory (``$XDG_CACHE_HOME/blurbench`` or
``~/.cache/blurbench``). A named sequence lives in ``<data root>/<dataset>/<folder>``.

Checksums: ``sha256`` holds an archive digest only where the dataset's publisher states one, and none was found
for any entry: the TUM RGB-D download page lists each sequence's ``.tgz`` (and ``.bag``) without a checksum,
Microsoft's download centre serves the 7-Scenes scene zips without one, NICE-SLAM's ``Replica.zip``
(cvg-data.inf.ethz.ch) comes without one, and ScanNet and Deblur-NeRF are fetched by hand. So ``sha256`` is
``None`` for every entry (digests measured by third parties are not publisher values and are not used), and a
download is verified by layout and file counts instead: ``datasets verify`` runs the family module's layout check
(the files its reader reads, every listed or paired file present and non-empty, the frame count when
``rgb_frames`` is known). After a download the archive's SHA-256 is recorded in
``<data root>/<dataset>/<folder>.sha256`` so later verifications can compare against it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

TUM_BASE = "https://cvg.cit.tum.de/rgbd/dataset"
SEVEN_SCENES_BASE = "https://download.microsoft.com/download/2/8/5/28564B23-0828-408F-8631-23B1EFF1DAC8"


@dataclass(frozen=True)
class NamedSequence:
    """One entry of the catalog.

    ``folder``: the directory the archive extracts to (relative to ``<data root>/<dataset>``);
    ``fmt``: the reader to open it with; ``url``: the official archive (``None``: manual download, see
    ``manual``); ``sha256``: the archive digest its publisher states (``None``: none published, see the module
    docstring); ``rgb_frames`` / ``associated_frames``: expected counts used by ``verify`` (``None`` when unknown).
    """

    name: str
    dataset: str
    folder: str
    fmt: str
    description: str
    url: str | None = None
    sha256: str | None = None
    size_mb: float | None = None
    rgb_frames: int | None = None
    associated_frames: int | None = None
    manual: str | None = None
    aliases: tuple[str, ...] = field(default_factory=tuple)
    licence: str = ""


def _tum(name: str, cam: str, seq: str, desc: str, rgb: int | None = None, assoc: int | None = None,
         size_mb: float | None = None, aliases: tuple[str, ...] = ()) -> NamedSequence:
    folder = f"rgbd_dataset_{cam}_{seq}"
    return NamedSequence(name, "tum", folder, "tum", desc, url=f"{TUM_BASE}/{cam}/{folder}.tgz", size_mb=size_mb,
                         rgb_frames=rgb, associated_frames=assoc, aliases=(folder, f"{cam}_{seq}") + aliases,
                         licence="CC BY 4.0 (TUM RGB-D benchmark, Sturm et al. IROS 2012)")


def _7scenes(scene: str) -> NamedSequence:
    return NamedSequence(f"7scenes_{scene}", "7scenes", scene, "7scenes",
                         f"Microsoft 7-Scenes '{scene}' (Kinect RGB-D, KinectFusion poses, seq-XX folders)",
                         url=f"{SEVEN_SCENES_BASE}/{scene}.zip",
                         licence="Microsoft Research, non-commercial research use")


def _replica(scene: str) -> NamedSequence:
    return NamedSequence(f"replica_{scene}", "replica", f"Replica/{scene}", "replica",
                         f"Replica '{scene}' as rendered for NICE-SLAM (results/frame*.jpg, depth*.png, traj.txt)",
                         url="https://cvg-data.inf.ethz.ch/nice-slam/data/Replica.zip",
                         licence="Replica dataset licence (Meta, research)")


CATALOG: tuple[NamedSequence, ...] = (
    _tum("fr1_desk", "freiburg1", "desk", "TUM fr1 desk: hand-held sweep over office desks (fast motion, blur)",
         rgb=613, assoc=573, size_mb=360),
    _tum("fr1_desk2", "freiburg1", "desk2", "TUM fr1 desk2: second desk sweep"),
    _tum("fr1_xyz", "freiburg1", "xyz", "TUM fr1 xyz: translations along the principal axes", rgb=798, assoc=792,
         size_mb=470),
    _tum("fr1_rpy", "freiburg1", "rpy", "TUM fr1 rpy: rotations about the principal axes"),
    _tum("fr1_room", "freiburg1", "room", "TUM fr1 room: loop through an office", assoc=1352, size_mb=830),
    _tum("fr1_360", "freiburg1", "360", "TUM fr1 360: full turn in place (fast rotation)"),
    _tum("fr1_plant", "freiburg1", "plant", "TUM fr1 plant: circling a plant"),
    _tum("fr1_teddy", "freiburg1", "teddy", "TUM fr1 teddy: circling a teddy bear"),
    _tum("fr2_xyz", "freiburg2", "xyz", "TUM fr2 xyz: slow translations, long sequence", rgb=3669, assoc=3615,
         size_mb=2100),
    _tum("fr2_desk", "freiburg2", "desk", "TUM fr2 desk: loop around a desk", rgb=2965, assoc=2893, size_mb=2000),
    _tum("fr2_rpy", "freiburg2", "rpy", "TUM fr2 rpy: slow rotations"),
    _tum("fr3_office", "freiburg3", "long_office_household",
         "TUM fr3 long office household: large loop around two desks", assoc=2488, size_mb=2400,
         aliases=("fr3_long_office_household",)),
    _tum("fr3_str_tex_far", "freiburg3", "structure_texture_far", "TUM fr3 structure + texture, far"),
    _tum("fr3_str_tex_near", "freiburg3", "structure_texture_near", "TUM fr3 structure + texture, near"),
    _tum("fr3_nstr_tex_near", "freiburg3", "nostructure_texture_near_withloop",
         "TUM fr3 no structure + texture, near, with loop"),
    *(_7scenes(s) for s in ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")),
    *(_replica(s) for s in ("room0", "room1", "room2", "office0", "office1", "office2", "office3", "office4")),
    NamedSequence("scannet_scene0000_00", "scannet", "scene0000_00", "scannet",
                  "ScanNet scene0000_00, exported with the ScanNet SensReader (color/ depth/ pose/ intrinsic/)",
                  manual="ScanNet requires signing its terms of use: request access at http://www.scan-net.org/, "
                         "download scene0000_00.sens, export it with SensReader (python reader.py --export_color_images "
                         "--export_depth_images --export_poses --export_intrinsics) into "
                         "<data root>/scannet/scene0000_00/",
                  licence="ScanNet Terms of Use (non-commercial)"),
    *(NamedSequence(f"deblurnerf_{s}", "deblurnerf", f"real_camera_motion_blur/blur{s}", "llff",
                    f"Deblur-NeRF real camera-motion-blur scene '{s}' (LLFF layout, sharp views every 8th)",
                    manual="download 'real_camera_motion_blur' from the Deblur-NeRF project's data link "
                           "(https://limacv.github.io/deblurnerf/) and extract it into <data root>/deblurnerf/",
                    licence="see the Deblur-NeRF project page")
      for s in ("ball", "basket", "buick", "coffee", "decoration", "girl", "heron", "parterre", "puppet", "stair")),
)

DEMO_NAME = "demo"


def find_named(name: str) -> NamedSequence | None:
    key = name.strip().lower()
    for entry in CATALOG:
        if key == entry.name or key in entry.aliases:
            return entry
    return None


def user_cache_dir() -> Path:
    from ..paths import cache_dir

    return cache_dir()


def resolve_data_root(data_root: str | Path | None = None) -> Path:
    """``data_root`` if given, else ``$BLURBENCH_DATA``, else the user cache directory."""
    if data_root:
        return Path(data_root).expanduser()
    env = os.environ.get("BLURBENCH_DATA")
    if env:
        return Path(env).expanduser()
    return user_cache_dir()


def sequence_dir(entry: NamedSequence, data_root: str | Path | None = None) -> Path:
    return resolve_data_root(data_root) / entry.dataset / entry.folder


def fetch_command(entry: NamedSequence, data_root: str | Path | None = None) -> str:
    """The exact command (or manual step) that puts ``entry`` in place."""
    if entry.url is None:
        return entry.manual or f"download {entry.name} manually"
    cmd = f"blurbench datasets download {entry.name}"
    if data_root:
        cmd += f" --data-root {data_root}"
    return cmd
