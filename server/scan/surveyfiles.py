"""Site-survey point files: LAS / LAZ (laspy, lazrs) and E57 (pye57), read in chunks.

Both readers yield (m, 3) float64 chunks of *local* coordinates: the file's
coordinates minus ``origin_m`` (3,), computed in float64 with the origin taken
off before anything else, so a point 6.7e6 m up a UTM northing keeps its
millimetres (float32 has a 0.5 m step there).

- LAS 1.0-1.4 and LAZ: the integer records X, Y, Z times the header's scales
  plus (offsets - origin_m); an optional classification filter. Read with
  laspy's chunk iterator, so a file of any size costs one chunk of memory.
- E57: every scan (data3D entry) placed by its own pose (rotation quaternion,
  translation), ``p = R p_scan + (t - origin_m)``; Cartesian coordinates, or
  spherical ones (range, azimuth, elevation) converted; points flagged invalid
  (cartesian/sphericalInvalidState != 0) skipped. Read block by block through
  libE57Format's compressed-vector reader (pye57), so a scan is never whole in
  memory either.

Failures raise ``PointFileError`` (pointfiles) with one line naming the file.
"""
from __future__ import annotations

import os
from typing import Callable, Iterator

import numpy as np

#: E57 point fields of the two coordinate systems.
E57_CARTESIAN = ("cartesianX", "cartesianY", "cartesianZ")
E57_SPHERICAL = ("sphericalRange", "sphericalAzimuth", "sphericalElevation")

Fail = Callable[[str], Exception]


# ------------------------------------------------------------------ LAS / LAZ
class LasSource:
    """An open LAS / LAZ file: its header facts, then ``chunks(origin_m)``.

    path : the file; fail(what) -> the exception to raise (names the file).
    classes : keep only points of these classification codes (None: all).
    """

    def __init__(self, path: str, fail: Fail, classes: frozenset[int] | None, chunk_points: int) -> None:
        import laspy

        self.path, self._fail, self.classes, self.chunk_points = path, fail, classes, chunk_points
        try:
            self._reader = laspy.open(path)
        except (laspy.LaspyException, ValueError, EOFError) as exc:
            raise fail(f"not a readable LAS / LAZ file ({exc})") from None
        except OSError as exc:
            raise fail(f"cannot read the file ({exc.strerror or exc})") from None
        h = self._reader.header
        self.n_declared = int(h.point_count)
        self.version = str(h.version)
        self.compressed = bool(h.are_points_compressed)
        self.class_counts = np.zeros(256, dtype=np.int64)
        self.n_read = 0
        try:
            self._check()
        except BaseException:
            self.close()
            raise

    def _check(self) -> None:
        import laspy

        h = self._reader.header
        if self.n_declared == 0:
            raise self._fail("the file holds no points (the LAS header's point count is 0)")
        if self.compressed and not laspy.LazBackend.detect_available():
            raise self._fail("LAZ (compressed) points, but laspy finds no LAZ backend to decompress them: "
                             "install lazrs (pip install lazrs) or laszip")
        if not self.compressed:
            need = int(h.offset_to_point_data) + self.n_declared * int(h.point_format.size)
            have = os.path.getsize(self.path)
            if have < need:
                raise self._fail(f"LAS file truncated: the header declares {self.n_declared} points of "
                                 f"{h.point_format.size} bytes from byte {h.offset_to_point_data} ({need} bytes), "
                                 f"the file has {have}")

    def bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The header's (mins, maxs), (3,) each, or None when they are not a box."""
        h = self._reader.header
        lo, hi = np.asarray(h.mins, dtype=np.float64), np.asarray(h.maxs, dtype=np.float64)
        if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (hi >= lo).all()) or (lo == hi).all():
            return None
        return lo, hi

    def chunks(self, origin_m: np.ndarray) -> Iterator[np.ndarray]:
        import laspy

        h = self._reader.header
        scales = np.asarray(h.scales, dtype=np.float64)
        shift = np.asarray(h.offsets, dtype=np.float64) - origin_m  # float64, before anything else
        classes = None if self.classes is None else np.array(sorted(self.classes), dtype=np.int64)
        it = self._reader.chunk_iterator(self.chunk_points)
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except laspy.LaspyException as exc:
                raise self._fail(f"cannot read the LAS points ({exc})") from None
            except Exception as exc:  # lazrs.LazrsError, ValueError of a short buffer: damaged or truncated data
                raise self._fail(f"damaged or truncated {'LAZ' if self.compressed else 'LAS'} point data after "
                                 f"{self.n_read} of {self.n_declared} points ({type(exc).__name__}: {exc})") from None
            m = len(rec)
            if m == 0:
                break
            self.n_read += m
            keep = None
            if classes is not None:
                cls = np.asarray(rec.classification, dtype=np.int64)
                self.class_counts += np.bincount(cls, minlength=256)[:256]
                keep = np.isin(cls, classes)
            out = np.empty((m, 3), dtype=np.float64)
            for j, raw in enumerate((rec.X, rec.Y, rec.Z)):
                np.multiply(np.asarray(raw), scales[j], out=out[:, j])
                out[:, j] += shift[j]
            yield out if keep is None else out[keep]
        if self.n_read < self.n_declared:
            raise self._fail(f"{'LAZ' if self.compressed else 'LAS'} file truncated: the header declares "
                             f"{self.n_declared} points, the file holds {self.n_read}")

    def present_classes(self) -> dict[int, int]:
        return {int(c): int(k) for c, k in enumerate(self.class_counts) if k}

    def close(self) -> None:
        self._reader.close()


# ------------------------------------------------------------------ E57
def _e57_error(exc: Exception) -> str:
    """libE57Format's first line (the rest is its debug context)."""
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


class E57Source:
    """An open E57 file: its scans, then ``chunks(origin_m)`` over all of them, each by its pose."""

    def __init__(self, path: str, fail: Fail, chunk_points: int) -> None:
        import pye57

        self.path, self._fail, self.chunk_points = path, fail, chunk_points
        try:
            self._e57 = pye57.E57(path)
        except Exception as exc:  # libe57.E57Exception; nothing else comes from opening
            raise fail(f"not a readable E57 file ({_e57_error(exc)})") from None
        try:
            self._scans = self._headers()
        except BaseException:
            self.close()
            raise
        self.n_declared = sum(n for _, n, _, _, _ in self._scans)
        self.n_read = 0

    def _headers(self) -> list[tuple[object, int, str, tuple[str, ...], tuple[np.ndarray, np.ndarray]]]:
        """Per scan: (header, point count, 'cartesian' | 'spherical', fields to read, (R, t))."""
        from scipy.spatial.transform import Rotation

        try:
            count = self._e57.scan_count
            headers = [self._e57.get_header(i) for i in range(count)]
        except Exception as exc:
            raise self._fail(f"damaged E57 file ({_e57_error(exc)})") from None
        if count == 0:
            raise self._fail("the E57 file holds no scans (its data3D is empty)")
        out = []
        for i, h in enumerate(headers):
            fields = tuple(h.point_fields)
            label = f"scan {i}" + (f" ({h['name'].value()!r})" if "name" in h.scan_fields else "")
            if all(f in fields for f in E57_CARTESIAN):
                kind, want, state = "cartesian", E57_CARTESIAN, "cartesianInvalidState"
            elif all(f in fields for f in E57_SPHERICAL):
                kind, want, state = "spherical", E57_SPHERICAL, "sphericalInvalidState"
            else:
                raise self._fail(f"{label} has no Cartesian coordinates (cartesianX / Y / Z), nor spherical ones "
                                 f"(sphericalRange / Azimuth / Elevation); its point fields: {list(fields)}")
            if state in fields:
                want = (*want, state)
            R, t = np.eye(3), np.zeros(3)
            if h.has_pose():
                try:  # E57 RigidBody: a missing rotation is the identity, a missing translation zero
                    pose = h["pose"]
                    q = np.array([pose["rotation"][k].value() for k in "wxyz"] if pose.isDefined("rotation")
                                 else [1.0, 0.0, 0.0, 0.0], dtype=np.float64)
                    t = np.array([pose["translation"][k].value() for k in "xyz"] if pose.isDefined("translation")
                                 else [0.0, 0.0, 0.0], dtype=np.float64)
                except Exception as exc:
                    raise self._fail(f"{label}: unreadable pose ({_e57_error(exc)})") from None
                if not (np.isfinite(q).all() and np.isfinite(t).all() and np.linalg.norm(q) > 1e-9):
                    raise self._fail(f"{label}: pose expected a finite non-zero quaternion and a finite translation, "
                                     f"got rotation (w, x, y, z) {q.tolist()}, translation {t.tolist()}")
                R = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()  # scipy: (x, y, z, w), normalised
            out.append((h, int(h.point_count), kind, want, (R, t)))
        return out

    def chunks(self, origin_m: np.ndarray) -> Iterator[np.ndarray]:
        for i, (h, n, kind, fields, (R, t)) in enumerate(self._scans):
            if n == 0:
                continue
            shift = t - origin_m  # float64: the survey-sized parts cancel before the small ones are added
            try:
                data, buffers = self._e57.make_buffers(list(fields), min(n, self.chunk_points))
                reader = h.points.reader(buffers)
            except Exception as exc:
                raise self._fail(f"scan {i}: cannot read its points ({_e57_error(exc)})") from None
            got = 0
            try:
                while True:
                    try:
                        k = reader.read()
                    except Exception as exc:
                        raise self._fail(f"scan {i}: damaged point data after {got} of {n} points "
                                         f"({_e57_error(exc)})") from None
                    if k == 0:
                        break
                    got += k
                    yield self._posed(data, k, kind, fields, R, shift)
            finally:
                reader.close()
            self.n_read += got
            if got < n:
                raise self._fail(f"scan {i}: E57 file truncated: {n} points declared, {got} read")

    @staticmethod
    def _posed(data: dict, k: int, kind: str, fields: tuple[str, ...], R: np.ndarray, shift: np.ndarray) -> np.ndarray:
        a, b, c = (np.array(data[f][:k], dtype=np.float64) for f in fields[:3])
        if kind == "spherical":  # E57: azimuth from +x towards +y, elevation from the xy plane
            rc = a * np.cos(c)
            a, b, c = rc * np.cos(b), rc * np.sin(b), a * np.sin(c)
        p = np.column_stack([a, b, c])
        if len(fields) == 4:  # the invalid-state field: 0 = a valid point
            p = p[np.asarray(data[fields[3]][:k]) == 0]
        return p @ R.T + shift

    def close(self) -> None:
        self._e57.close()
