"""Durable cloud store: one checksummed file per cloud, written atomically.

A file is ``MAGIC`` + sha256 (32 bytes) of the rest + header length (u64 LE) +
header (a msgpack map {name, frame, pairs, n_points, dtype "<f8", deleted, and speed_bound_m_s
when the cloud has one}) +
the points as raw little-endian float64, C order. The points are written and
hashed straight from the array (no copies: big puts must not hold the GIL for
long while the distance loop runs). Writes go to a temp
file, fsync, rename over the target, fsync the directory, so a crash leaves the
old file or the new one. On load a damaged file (bad magic, truncated, wrong
checksum, undecodable) is reported and skipped, never fatal.
"""
from __future__ import annotations

import hashlib
import logging
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import msgpack
import msgspec
import numpy as np

from clearance.proto.checks import check_name, check_points, check_speed
from clearance.proto.errors import StoreError
from clearance.proto.messages import Pair

log = logging.getLogger("clearance.store")

MAGIC = b"CLEARANCE-CLOUD-2\n"
SUFFIX = ".cloud"


@dataclass(frozen=True, eq=False)
class StoredCloud:
    """A cloud as stored: points_local (n, 3) float64 metres in ``frame``; or a
    tombstone (``deleted``) that hides a scene cloud of that name on restart."""

    name: str
    frame: str
    points_local: np.ndarray | None
    pairs: tuple[Pair, ...] = ()
    deleted: bool = False
    #: the cloud's speed bound when it was put (m/s, server.service.speeds); None: older files
    speed_bound_m_s: float | None = None


def points_sha256(points: np.ndarray) -> str:
    """Hex sha256 of (n, 3) points as little-endian float64, C order (the wire checksum)."""
    a = np.ascontiguousarray(points, dtype="<f8")
    return hashlib.sha256(memoryview(a.reshape(-1).view(np.uint8))).hexdigest()


class CloudStore:
    """Files ``<dir>/<name>.cloud``; names are check_name()d, so safe as file names."""

    def __init__(self, directory: str | os.PathLike) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)

    def path(self, name: str) -> Path:
        return self.dir / (check_name(name, "cloud name") + SUFFIX)

    # ---------------------------------------------------------------- write
    def put(self, rec: StoredCloud) -> None:
        """Write ``rec`` durably (atomic replace); raises StoreError on failure."""
        pts = np.zeros((0, 3), "<f8") if rec.deleted else np.ascontiguousarray(rec.points_local, dtype="<f8")
        head_map = {"name": rec.name, "frame": rec.frame, "pairs": [msgspec.to_builtins(p) for p in rec.pairs],
                    "n_points": int(pts.shape[0]), "dtype": "<f8", "deleted": bool(rec.deleted)}
        if rec.speed_bound_m_s is not None:
            head_map["speed_bound_m_s"] = float(rec.speed_bound_m_s)
        header = msgpack.packb(head_map, use_bin_type=True)
        head = struct.pack("<Q", len(header)) + header
        body = memoryview(pts.reshape(-1).view(np.uint8))
        h = hashlib.sha256(head)
        h.update(body)  # hashlib releases the GIL on big buffers
        self._write_atomic(self.path(rec.name), (MAGIC + h.digest() + head, body))

    def delete(self, name: str, *, tombstone: bool = False) -> None:
        """Forget cloud ``name``; with ``tombstone`` remember that it was deleted."""
        if tombstone:
            self.put(StoredCloud(name, "world", None, (), deleted=True))
            return
        p = self.path(name)
        try:
            p.unlink(missing_ok=True)
            self._fsync_dir()
        except OSError as exc:
            raise StoreError(f"store: could not delete {p}: {exc}") from None

    def _write_atomic(self, path: Path, parts: tuple) -> None:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            with open(tmp, "wb") as f:
                for part in parts:
                    f.write(part)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
            self._fsync_dir()
        except OSError as exc:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass
            raise StoreError(f"store: could not write {path}: {exc}") from None

    def _fsync_dir(self) -> None:
        fd = os.open(self.dir, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    # ----------------------------------------------------------------- read
    def load_all(self) -> tuple[list[StoredCloud], list[tuple[Path, str]]]:
        """Every readable record, and (path, reason) for each damaged file (skipped)."""
        good: list[StoredCloud] = []
        bad: list[tuple[Path, str]] = []
        for p in sorted(self.dir.glob(".*" + SUFFIX + ".*.tmp")):
            # a write cut short by a crash: never renamed, so never acknowledged
            log.warning("store: removing %s, an unfinished write (the put it belongs to was not acknowledged)", p)
            try:
                p.unlink()
            except OSError as exc:
                log.error("store: cannot remove %s: %s", p, exc)
        for p in sorted(self.dir.glob("*" + SUFFIX)):
            try:
                good.append(self._read(p))
            except (StoreError, OSError) as exc:
                bad.append((p, str(exc)))
                log.error("store: skipping damaged file %s: %s", p, exc)
        return good, bad

    def _read(self, p: Path) -> StoredCloud:
        blob = p.read_bytes()
        if not blob.startswith(MAGIC):
            raise StoreError(f"bad magic (not a clearance cloud file, or truncated to {len(blob)} bytes)")
        digest, rest = blob[len(MAGIC) : len(MAGIC) + 32], memoryview(blob)[len(MAGIC) + 32 :]
        if len(digest) != 32 or hashlib.sha256(rest).digest() != digest:
            raise StoreError(f"checksum mismatch ({len(blob)} bytes: truncated or corrupted)")
        try:
            (n_head,) = struct.unpack_from("<Q", rest)
            body = msgpack.unpackb(rest[8 : 8 + n_head], raw=False)
            name = check_name(body["name"], "name")
            if name + SUFFIX != p.name:
                raise StoreError(f"file holds cloud {name!r}, not {p.stem!r}")
            frame = check_name(body.get("frame", "world"), "frame")
            pairs = tuple(msgspec.convert(x, Pair) for x in body.get("pairs", []))
            if body.get("deleted"):
                return StoredCloud(name, frame, None, pairs, deleted=True)
            raw = rest[8 + n_head :]
            n = int(body["n_points"])
            if body.get("dtype") != "<f8" or len(raw) != n * 24:
                raise StoreError(f"points: expected {n} x 3 <f8 ({n * 24} bytes), got {len(raw)} bytes of {body.get('dtype')}")
            pts = check_points(np.frombuffer(raw, dtype="<f8").reshape(n, 3), "points")
            speed = body.get("speed_bound_m_s")
            speed = None if speed is None else check_speed(speed, "speed_bound_m_s")
        except StoreError:
            raise
        except Exception as exc:  # a valid checksum over a bad body: written by a bug
            raise StoreError(f"undecodable body ({type(exc).__name__}: {exc})") from None
        return StoredCloud(name, frame, pts, pairs, speed_bound_m_s=speed)
