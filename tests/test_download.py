"""Download, resume, extraction safety and verification, against a local HTTP server on 127.0.0.1."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import re
import socket
import stat
import tarfile
import threading
import urllib.parse
import zipfile
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np
import pytest

from blurbench.datasets import download as dl
from blurbench.datasets.catalog import NamedSequence, fetch_command, sequence_dir
from blurbench.datasets.download import (download_file, download_sequence, extract_archive, verify_sequence)
from blurbench.errors import BlurbenchError, DataFormatError, DataMissingError, DownloadError

SEQ = "rgbd_dataset_freiburg1_xyz"
TIMEOUT_S = 5


# ---------------------------------------------------------------------------------------------------
# local HTTP server
# ---------------------------------------------------------------------------------------------------

class ServerState:
    def __init__(self, root: Path):
        self.root = root
        self.base = ""
        self.cuts: list[int] = []  # request k sends only cuts[k] body bytes, then drops the connection
        self.ignore_range = False  # answer 200 with the whole file even to a Range request
        self.requests: list[tuple[str, str | None, int]] = []  # (path, Range header, status)
        self.lock = threading.Lock()

    def url(self, name: str) -> str:
        return f"{self.base}/{urllib.parse.quote(name)}"


class RangeHandler(BaseHTTPRequestHandler):
    state: ServerState  # set on a subclass per server

    def log_message(self, format, *args):  # noqa: A002 - keep pytest output clean
        pass

    def do_GET(self):
        st = self.state
        rel = urllib.parse.unquote(urllib.parse.urlsplit(self.path).path).lstrip("/")
        rng = self.headers.get("Range")
        f = st.root / rel
        if not rel or "/" in rel or not f.is_file():
            with st.lock:
                st.requests.append((rel, rng, 404))
            self.send_error(404)
            return
        data = f.read_bytes()
        n = len(data)
        start, status = 0, 200
        if rng and not st.ignore_range:
            m = re.fullmatch(r"bytes=(\d+)-", rng.strip())
            assert m, rng
            start = int(m.group(1))
            if start >= n:
                with st.lock:
                    st.requests.append((rel, rng, 416))
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{n}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            status = 206
        body = data[start:]
        with st.lock:
            cut = st.cuts.pop(0) if st.cuts else None
            st.requests.append((rel, rng, status))
        self.send_response(status)
        if status == 206:
            self.send_header("Content-Range", f"bytes {start}-{n - 1}/{n}")
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Content-Type", "application/octet-stream")
        self.end_headers()
        if cut is not None and cut < len(body):
            self.wfile.write(body[:cut])
            self.wfile.flush()
            self.close_connection = True
            self.connection.shutdown(socket.SHUT_RDWR)
            return
        self.wfile.write(body)


@pytest.fixture
def server(tmp_path, monkeypatch):
    for var in ("http_proxy", "HTTP_PROXY", "https_proxy", "HTTPS_PROXY", "all_proxy", "ALL_PROXY"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("no_proxy", "127.0.0.1")
    monkeypatch.setattr(dl, "RETRY_BACKOFF_S", 0.0)
    root = tmp_path / "srv"
    root.mkdir()
    state = ServerState(root)
    handler = type("Handler", (RangeHandler,), {"state": state})
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    httpd.daemon_threads = True
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    try:
        host, port = httpd.server_address[:2]
        state.base = f"http://{host}:{port}"
        yield state
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(timeout=5)


# ---------------------------------------------------------------------------------------------------
# test data
# ---------------------------------------------------------------------------------------------------

def make_tum_folder(parent: Path, name: str = SEQ, n: int = 3) -> Path:
    d = parent / name
    (d / "rgb").mkdir(parents=True)
    (d / "depth").mkdir()
    rng = np.random.default_rng(0)
    rgb, dep, gt = ["# color images"], ["# depth maps"], ["# timestamp tx ty tz qx qy qz qw"]
    for i in range(n):
        t = 1305031102.175304 + 0.0333 * i
        assert cv2.imwrite(str(d / "rgb" / f"{t:.6f}.png"), rng.integers(0, 256, (6, 8, 3), dtype=np.uint8))
        assert cv2.imwrite(str(d / "depth" / f"{t:.6f}.png"), rng.integers(1, 9000, (6, 8), dtype=np.uint16))
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep.append(f"{t:.6f} depth/{t:.6f}.png")
        gt.append(f"{t:.4f} {0.01 * i:.4f} 0.0 0.0 0.0 0.0 0.0 1.0")
    (d / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (d / "depth.txt").write_text("\n".join(dep) + "\n")
    (d / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    (d / "noise.bin").write_bytes(rng.bytes(48 * 1024))  # incompressible: the archive is big enough to cut
    return d


def make_tgz(src: Path, out: Path, arcname: str | None = None) -> Path:
    with tarfile.open(out, "w:gz") as tf:
        tf.add(src, arcname=arcname if arcname is not None else src.name)
    return out


def make_zip(src: Path, out: Path, arcname: str | None = None) -> Path:
    prefix = arcname if arcname is not None else src.name
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(src.rglob("*")):
            rel = p.relative_to(src).as_posix()
            zf.write(p, f"{prefix}/{rel}" if prefix else rel)
    return out


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def tum_entry(**kw) -> NamedSequence:
    fields = dict(name="test_fr1_xyz", dataset="tum", folder=SEQ, fmt="tum", description="test sequence",
                  url="http://127.0.0.1:9/not-contacted.tgz", rgb_frames=3)
    fields.update(kw)
    return NamedSequence(**fields)


@pytest.fixture
def tum_tgz(server, tmp_path) -> Path:
    src = make_tum_folder(tmp_path / "build")
    return make_tgz(src, server.root / f"{SEQ}.tgz")


# ---------------------------------------------------------------------------------------------------
# download_sequence end to end
# ---------------------------------------------------------------------------------------------------

def test_download_sequence_tgz_extracts_verifies_and_is_idempotent(server, tum_tgz, tmp_path, capsys):
    data_root = tmp_path / "data"
    entry = tum_entry()
    path = download_sequence(entry, data_root, progress=True, url_override=server.url(tum_tgz.name))
    assert path == sequence_dir(entry, data_root) == data_root / "tum" / SEQ
    assert (path / "rgb.txt").is_file() and len(list((path / "rgb").glob("*.png"))) == 3
    record = data_root / "tum" / f"{SEQ}.sha256"
    assert record.read_text().split() == [sha(tum_tgz), tum_tgz.name]
    assert not (data_root / "tum" / ".downloads").exists()  # archive deleted, empty folder removed
    assert sorted(p.name for p in (data_root / "tum").iterdir()) == [SEQ, f"{SEQ}.sha256"]
    assert "B" in capsys.readouterr().err  # the tqdm byte progress bar goes to stderr
    rep = verify_sequence(entry, data_root)
    assert rep.ok, rep.summary()
    names = [c[0] for c in rep.checks]
    assert {"rgb.txt", "depth.txt", "groundtruth.txt", "rgb files", "depth files", "rgb frame count"} <= set(names)
    assert sha(tum_tgz) in dict((c[0], c[2]) for c in rep.checks)["checksum record"]
    assert "OK" in rep.summary()

    n_requests = len(server.requests)
    again = download_sequence(entry, data_root, progress=False, url_override=server.url(tum_tgz.name))
    assert again == path
    assert len(server.requests) == n_requests  # already present and verified: nothing fetched


def test_download_sequence_zip_with_known_sha_keeps_archive(server, tmp_path):
    src = make_tum_folder(tmp_path / "build")
    archive = make_zip(src, server.root / f"{SEQ}.zip")
    entry = tum_entry(sha256=sha(archive).upper())  # comparison is case-insensitive
    data_root = tmp_path / "data"
    path = download_sequence(entry, data_root, progress=False, keep_archive=True, url_override=server.url(archive.name))
    kept = data_root / "tum" / ".downloads" / archive.name
    assert kept.read_bytes() == archive.read_bytes()
    assert (path / "groundtruth.txt").read_text() == (src / "groundtruth.txt").read_text()
    assert verify_sequence(entry, data_root).ok


def test_manual_only_entry_raises_with_hint(tmp_path):
    entry = NamedSequence("manual_scene", "scannet", "scene0000_00", "scannet", "manual test entry",
                          manual="sign the terms of use, then export with SensReader")
    with pytest.raises(DataMissingError) as exc:
        download_sequence(entry, tmp_path / "data", progress=False)
    assert exc.value.hint == "sign the terms of use, then export with SensReader"
    assert "sign the terms" in str(exc.value)
    assert not (tmp_path / "data").exists()


# ---------------------------------------------------------------------------------------------------
# download_file: resume, restart, checksum, errors
# ---------------------------------------------------------------------------------------------------

def test_resume_after_dropped_connection(server, tum_tgz, tmp_path):
    size = tum_tgz.stat().st_size
    assert size > 30000
    server.cuts = [size // 3]  # the first response stops after a third of the file
    dest = tmp_path / "dl" / tum_tgz.name
    got = download_file(server.url(tum_tgz.name), dest, progress=False, chunk_size=4096, timeout_s=TIMEOUT_S)
    assert got == sha(tum_tgz)
    assert dest.read_bytes() == tum_tgz.read_bytes()
    assert not dest.with_suffix(dest.suffix + ".part").exists()
    assert [(r, s) for _, r, s in server.requests] == [(None, 200), (f"bytes={size // 3}-", 206)]


def test_resume_existing_part_and_complete_part(server, tum_tgz, tmp_path):
    data = tum_tgz.read_bytes()
    dest = tmp_path / "dl" / tum_tgz.name
    part = dest.with_suffix(dest.suffix + ".part")
    part.parent.mkdir(parents=True)
    part.write_bytes(data[:1000])
    assert download_file(server.url(tum_tgz.name), dest, progress=False, timeout_s=TIMEOUT_S) == sha(tum_tgz)
    assert dest.read_bytes() == data
    assert server.requests[-1][1:] == ("bytes=1000-", 206)

    dest.unlink()
    part.write_bytes(data)  # a complete part: the server answers 416
    assert download_file(server.url(tum_tgz.name), dest, progress=False, timeout_s=TIMEOUT_S) == sha(tum_tgz)
    assert dest.read_bytes() == data and not part.exists()
    assert server.requests[-1][2] == 416


def test_restart_from_zero_when_server_ignores_range(server, tum_tgz, tmp_path):
    server.ignore_range = True
    dest = tmp_path / "dl" / tum_tgz.name
    part = dest.with_suffix(dest.suffix + ".part")
    part.parent.mkdir(parents=True)
    part.write_bytes(b"garbage that must not survive" * 10)
    got = download_file(server.url(tum_tgz.name), dest, progress=False, timeout_s=TIMEOUT_S)
    assert got == sha(tum_tgz) and dest.read_bytes() == tum_tgz.read_bytes()
    assert server.requests[-1][1:] == (f"bytes={29 * 10}-", 200)


def test_retries_exhausted_keeps_part_and_next_call_resumes(server, tum_tgz, tmp_path):
    server.cuts = [500, 500, 500]
    dest = tmp_path / "dl" / tum_tgz.name
    part = dest.with_suffix(dest.suffix + ".part")
    with pytest.raises(DownloadError, match="3 attempt"):
        download_file(server.url(tum_tgz.name), dest, progress=False, timeout_s=TIMEOUT_S, retries=2)
    assert part.stat().st_size == 1500 and not dest.exists()
    assert download_file(server.url(tum_tgz.name), dest, progress=False, timeout_s=TIMEOUT_S) == sha(tum_tgz)
    assert dest.read_bytes() == tum_tgz.read_bytes()
    assert server.requests[-1][1:] == ("bytes=1500-", 206)


def test_checksum_mismatch(server, tum_tgz, tmp_path):
    url = server.url(tum_tgz.name)
    dest = tmp_path / "dl" / tum_tgz.name
    wrong = "0" * 64
    with pytest.raises(DownloadError) as exc:
        download_file(url, dest, expected_sha256=wrong, progress=False, timeout_s=TIMEOUT_S)
    msg = str(exc.value)
    assert url in msg and wrong in msg and sha(tum_tgz) in msg
    assert not dest.exists() and not dest.with_suffix(dest.suffix + ".part").exists()

    data_root = tmp_path / "data"
    entry = tum_entry(sha256=wrong)
    with pytest.raises(DownloadError):
        download_sequence(entry, data_root, progress=False, url_override=url)
    assert not sequence_dir(entry, data_root).exists()
    assert not (data_root / "tum" / f"{SEQ}.sha256").exists()
    assert not any(p.is_file() for p in (data_root / "tum").rglob("*"))


def test_http_404_fails_without_retry(server, tmp_path):
    with pytest.raises(DownloadError, match="404"):
        download_file(server.url("missing.tgz"), tmp_path / "x.tgz", progress=False, timeout_s=TIMEOUT_S)
    assert len(server.requests) == 1


# ---------------------------------------------------------------------------------------------------
# extract_archive
# ---------------------------------------------------------------------------------------------------

def _tar_with(path: Path, members: list[tuple[str, str, bytes | str]]) -> Path:
    """members: (kind, name, payload) with kind 'file' (bytes) or 'sym' / 'hard' (link target)."""
    with tarfile.open(path, "w:gz") as tf:
        for kind, name, payload in members:
            ti = tarfile.TarInfo(name)
            if kind == "file":
                ti.size = len(payload)
                tf.addfile(ti, io.BytesIO(payload))
            else:
                ti.type = tarfile.SYMTYPE if kind == "sym" else tarfile.LNKTYPE
                ti.linkname = payload
                tf.addfile(ti)
    return path


@pytest.mark.parametrize("members", [
    [("file", f"{SEQ}/rgb.txt", b"x"), ("file", f"{SEQ}/../../evil.txt", b"evil")],
    [("file", f"{SEQ}/rgb.txt", b"x"), ("file", "/tmp/blurbench-test-evil-abs.txt", b"evil")],
    [("sym", f"{SEQ}/link", "/etc"), ("file", f"{SEQ}/link/evil.txt", b"evil")],
    [("sym", f"{SEQ}/up", "../../.."), ("file", f"{SEQ}/up/evil.txt", b"evil")],
    [("sym", f"{SEQ}/d", "."), ("sym", f"{SEQ}/d/e", "../..")],
    [("file", f"{SEQ}/a", b"x"), ("hard", f"{SEQ}/h", "../outside.txt")],
], ids=["dotdot", "absolute", "symlink-absolute", "symlink-up", "symlink-chain", "hardlink-out"])
def test_path_traversal_rejected_tar(tmp_path, members):
    archive = _tar_with(tmp_path / "evil.tgz", members)
    dest_parent = tmp_path / "a" / "b" / "data"
    dest_parent.mkdir(parents=True)
    with pytest.raises(DataFormatError, match="refusing"):
        extract_archive(archive, dest_parent, SEQ)
    assert list(dest_parent.iterdir()) == []  # no half-extracted folder, no temporary left
    assert not list(tmp_path.rglob("evil.txt"))
    assert not Path("/tmp/blurbench-test-evil-abs.txt").exists()


@pytest.mark.parametrize("evil", ["dotdot", "symlink"])
def test_path_traversal_rejected_zip(tmp_path, evil):
    archive = tmp_path / "evil.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr(f"{SEQ}/rgb.txt", "x")
        if evil == "dotdot":
            zf.writestr("../evil.txt", "evil")
        else:
            link = zipfile.ZipInfo(f"{SEQ}/link")
            link.external_attr = (stat.S_IFLNK | 0o777) << 16
            zf.writestr(link, "../../evil.txt")
    dest_parent = tmp_path / "data"
    # zip members are written by zipfile, which has no links: a symbolic-link member is refused whatever it names
    with pytest.raises(DataFormatError, match="path traversal" if evil == "dotdot" else "symbolic link; refusing"):
        extract_archive(archive, dest_parent, SEQ)
    assert list(dest_parent.iterdir()) == []
    assert not (tmp_path / "evil.txt").exists()


def test_links_inside_the_archive_are_kept(tmp_path):
    archive = _tar_with(tmp_path / "ok.tgz", [("file", f"{SEQ}/rgb/1.png", b"png"), ("sym", f"{SEQ}/latest.png",
                                              "rgb/1.png"), ("hard", f"{SEQ}/copy.png", f"{SEQ}/rgb/1.png")])
    out = extract_archive(archive, tmp_path / "data", SEQ)
    assert (out / "latest.png").is_symlink() and (out / "latest.png").read_bytes() == b"png"
    assert (out / "copy.png").read_bytes() == b"png"


@pytest.mark.parametrize("kind", ["fifo", "chardev", "updir-link"])
def test_special_members_and_updir_links_rejected_tar(tmp_path, kind):
    archive = tmp_path / "special.tgz"
    with tarfile.open(archive, "w:gz") as tf:
        ti = tarfile.TarInfo(f"{SEQ}/rgb.txt")
        ti.size = 1
        tf.addfile(ti, io.BytesIO(b"x"))
        if kind == "updir-link":  # stays inside the archive, but '..' link targets are refused outright
            ti = tarfile.TarInfo(f"{SEQ}/sub/link")
            ti.type, ti.linkname = tarfile.SYMTYPE, "../rgb.txt"
        else:
            ti = tarfile.TarInfo(f"{SEQ}/dev")
            ti.type = tarfile.FIFOTYPE if kind == "fifo" else tarfile.CHRTYPE
        tf.addfile(ti)
    dest_parent = tmp_path / "data"
    with pytest.raises(DataFormatError, match="refusing"):
        extract_archive(archive, dest_parent, SEQ)
    assert list(dest_parent.iterdir()) == []


def test_tar_extraction_needs_the_data_filter(tmp_path, monkeypatch, tum_tgz):
    monkeypatch.delattr(dl.tarfile, "data_filter")  # as on Python < 3.11.4
    with pytest.raises(BlurbenchError, match=r"Python >= 3\.11\.4"):
        extract_archive(tum_tgz, tmp_path / "data", SEQ)
    assert list((tmp_path / "data").iterdir()) == []


def test_existing_destination_not_overwritten(server, tum_tgz, tmp_path):
    dest_parent = tmp_path / "data" / "tum"
    user = dest_parent / SEQ
    user.mkdir(parents=True)
    (user / "my_notes.txt").write_text("user data")
    assert extract_archive(tum_tgz, dest_parent, SEQ) == user
    assert (user / "my_notes.txt").read_text() == "user data" and not (user / "rgb.txt").exists()

    # download_sequence leaves a present (even failing) folder alone and fetches nothing
    entry = tum_entry()
    assert download_sequence(entry, tmp_path / "data", progress=False, url_override=server.url(tum_tgz.name)) == user
    assert (user / "my_notes.txt").exists() and server.requests == []

    # explicit overwrite replaces it
    assert extract_archive(tum_tgz, dest_parent, SEQ, overwrite=True) == user
    assert (user / "rgb.txt").is_file() and not (user / "my_notes.txt").exists()
    assert sorted(p.name for p in dest_parent.iterdir()) == [SEQ]


@pytest.mark.parametrize("layout", ["flat", "renamed", "wrapped"])
def test_extract_other_layouts(tmp_path, layout):
    src = make_tum_folder(tmp_path / "build", n=2)
    archive = tmp_path / "a.tar"
    with tarfile.open(archive, "w") as tf:
        if layout == "flat":  # no top-level folder: the content is the sequence
            for p in sorted(src.iterdir()):
                tf.add(p, arcname=p.name)
        elif layout == "renamed":  # a single top-level folder of another name
            tf.add(src, arcname="xyz_v2")
        else:  # an extra wrapper folder around the expected one
            tf.add(src, arcname=f"wrapper/{SEQ}")
    out = extract_archive(archive, tmp_path / "data", SEQ)
    assert out == tmp_path / "data" / SEQ
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in src.iterdir())
    assert [p.name for p in (tmp_path / "data").iterdir()] == [SEQ]


def test_nested_folder_replica(server, tmp_path):
    build = tmp_path / "build" / "Replica"
    for scene in ("room0", "office0"):
        res = build / scene / "results"
        res.mkdir(parents=True)
        for i in range(2):
            cv2.imwrite(str(res / f"frame{i:06d}.jpg"), np.full((4, 4, 3), 100, np.uint8))
            cv2.imwrite(str(res / f"depth{i:06d}.png"), np.full((4, 4), 1000, np.uint16))
        (build / scene / "traj.txt").write_text(("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n") * 2)
    archive = make_zip(build, server.root / "Replica.zip")
    entry = NamedSequence("test_replica_room0", "replica", "Replica/room0", "replica", "test", url=server.url("x.zip"))
    data_root = tmp_path / "data"
    path = download_sequence(entry, data_root, progress=False, url_override=server.url(archive.name))
    assert path == data_root / "replica" / "Replica" / "room0"
    assert (data_root / "replica" / "Replica" / "office0" / "traj.txt").is_file()
    assert (data_root / "replica" / "Replica.sha256").read_text().split()[0] == sha(archive)
    rep = verify_sequence(entry, data_root)
    assert rep.ok, rep.summary()


def test_7scenes_inner_zips_are_extracted(server, tmp_path):
    seq = tmp_path / "build" / "seq-01"
    seq.mkdir(parents=True)
    for i in range(2):
        cv2.imwrite(str(seq / f"frame-{i:06d}.color.png"), np.zeros((4, 4, 3), np.uint8))
        cv2.imwrite(str(seq / f"frame-{i:06d}.depth.png"), np.ones((4, 4), np.uint16))
        (seq / f"frame-{i:06d}.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    chess = tmp_path / "build" / "chess"
    chess.mkdir()
    make_zip(seq, chess / "seq-01.zip")
    (chess / "TrainSplit.txt").write_text("sequence1\n")
    archive = make_zip(chess, server.root / "chess.zip")
    entry = NamedSequence("test_chess", "7scenes", "chess", "7scenes", "test", url=server.url("chess.zip"))
    path = download_sequence(entry, tmp_path / "data", progress=False)
    assert (path / "seq-01" / "frame-000001.color.png").is_file()
    assert not (path / "seq-01.zip").exists()
    rep = verify_sequence(entry, tmp_path / "data")
    assert rep.ok, rep.summary()
    assert archive.is_file()


# ---------------------------------------------------------------------------------------------------
# verify_sequence
# ---------------------------------------------------------------------------------------------------

def test_verify_reports_missing_listed_file_and_missing_folder(tmp_path):
    data_root = tmp_path / "data"
    entry = tum_entry()
    missing = verify_sequence(entry, data_root)
    assert not missing.ok
    assert missing.checks == [("folder", False, fetch_command(entry, data_root))]
    assert "blurbench datasets download test_fr1_xyz" in missing.summary()

    seq = make_tum_folder(data_root / "tum")
    assert verify_sequence(entry, data_root).ok
    victim = sorted((seq / "rgb").glob("*.png"))[1]
    victim.unlink()
    rep = verify_sequence(entry, data_root)
    assert not rep.ok
    failed = {name: detail for name, passed, detail in rep.checks if not passed}
    assert list(failed) == ["rgb files"]
    assert f"rgb/{victim.name}" in failed["rgb files"]
    assert "FAIL" in rep.summary() and victim.name in rep.summary()

    # a frame-count mismatch and an unparsable list are reported too
    rep = verify_sequence(dataclasses.replace(entry, rgb_frames=798), data_root)
    assert ("rgb frame count", False, "3 colour frames, expected 798") in rep.checks
    (seq / "depth.txt").write_text("not a timestamp\n")
    rep = verify_sequence(entry, data_root)
    assert any(name == "depth.txt" and not passed and "line 1" in detail for name, passed, detail in rep.checks)
