"""Labelled point clouds and meshes, read in chunks so that a cloud of any size needs bounded memory:

- PLY (ascii, binary little- or big-endian) with x, y, z and a per-vertex label, or a triangle
  mesh with a per-face label (or, without one, the label of each face's first vertex). A mesh's
  faces are streamed and sampled at `spacing`; its vertices are read whole (12 bytes each);
- NPZ with `points` (or `xyz`) float [N, 3] and `labels` (or `label`) integer [N], read member by
  member from the zip, compressed or not.

`chunks(path, chunk, spacing)` yields (xyz float64 [n, 3], label int64 [n]) with n ≤ chunk."""

from __future__ import annotations

import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
             "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
             "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
LABEL_FIELDS = ("label", "class", "semantic", "semantic_label", "scalar_label", "category")


class CloudError(ValueError):
    """A cloud file that cannot be read; the message names the file and what is wrong."""


@dataclass(frozen=True)
class Element:
    name: str
    count: int
    props: tuple[tuple, ...]  # ("scalar", name, dtype) or ("list", name, count dtype, item dtype)


@dataclass(frozen=True)
class PlyHeader:
    fmt: str  # ascii | binary_little_endian | binary_big_endian
    elements: tuple[Element, ...]
    data_offset: int

    def element(self, name: str) -> Element | None:
        return next((e for e in self.elements if e.name == name), None)


def read_ply_header(path: Path) -> PlyHeader:
    with path.open("rb") as fh:
        if fh.readline().strip() != b"ply":
            raise CloudError(f"{path} is not a PLY file (no 'ply' line)")
        fmt, elements, cur = None, [], None
        while True:
            line = fh.readline()
            if not line:
                raise CloudError(f"{path}: the PLY header has no end_header")
            words = line.decode("ascii", "replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                cur = (words[1], int(words[2]), [])
                elements.append(cur)
            elif words[0] == "property" and cur is not None:
                try:
                    if words[1] == "list":
                        cur[2].append(("list", words[4], PLY_TYPES[words[2]], PLY_TYPES[words[3]]))
                    else:
                        cur[2].append(("scalar", words[2], PLY_TYPES[words[1]]))
                except (KeyError, IndexError):
                    raise CloudError(f"{path}: PLY property line not understood: {line.strip()!r}") from None
            elif words[0] == "end_header":
                break
        if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
            raise CloudError(f"{path}: unknown PLY format {fmt!r}")
        return PlyHeader(fmt, tuple(Element(n, c, tuple(p)) for n, c, p in elements), fh.tell())


def _label_field(props, label_field: str | None, path: Path, what: str) -> str | None:
    names = [p[1] for p in props if p[0] == "scalar"]
    if label_field:
        if label_field not in names:
            raise CloudError(f"{path}: the {what} have no property {label_field!r} (they have {names})")
        return label_field
    return next((n for n in LABEL_FIELDS if n in names), None)


def _scalar_dtype(el: Element, order: str, path: Path) -> np.dtype:
    if any(p[0] == "list" for p in el.props):
        raise CloudError(f"{path}: element {el.name} has list properties where none are expected")
    return np.dtype([(p[1], order + p[2]) for p in el.props])


def chunks(path: str | Path, chunk: int = 2_000_000, spacing: float = 0.1,
           label_field: str | None = None) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Labelled points of a PLY or NPZ file, at most `chunk` per item (see the module's docstring)."""
    path = Path(path)
    if not path.is_file():
        raise CloudError(f"no cloud file {path}")
    if path.suffix.lower() == ".npz":
        yield from _npz_chunks(path, chunk)
    elif path.suffix.lower() == ".ply":
        yield from _ply_chunks(path, chunk, spacing, label_field)
    else:
        raise CloudError(f"{path}: a cloud is a .ply or .npz file")


def _ply_chunks(path: Path, chunk: int, spacing: float, label_field: str | None):
    h = read_ply_header(path)
    vertex, face = h.element("vertex"), h.element("face")
    if vertex is None:
        raise CloudError(f"{path}: the PLY file has no vertex element")
    if [e.name for e in h.elements[:1]] != ["vertex"]:
        raise CloudError(f"{path}: the vertex element must come first")
    for axis in "xyz":
        if axis not in [p[1] for p in vertex.props]:
            raise CloudError(f"{path}: the vertices have no {axis}")
    v_label = _label_field(vertex.props, label_field if face is None else None, path, "vertices")
    f_label = _label_field(face.props, label_field, path, "faces") if face is not None else None
    if face is None and v_label is None:
        raise CloudError(f"{path}: the vertices have no label property (one of {LABEL_FIELDS}; or --label-field)")
    if face is not None and f_label is None and v_label is None:
        raise CloudError(f"{path}: the mesh has no per-face or per-vertex label (one of {LABEL_FIELDS})")
    with path.open("rb") as fh:
        fh.seek(h.data_offset)
        if face is None:
            for rec in _records(fh, h, vertex, chunk, path):
                yield _xyz(rec), rec[v_label].astype(np.int64)
            return
        verts = np.concatenate([r for r in _records(fh, h, vertex, chunk, path)]) if vertex.count else None
        xyz = _xyz(verts)
        v_labels = verts[v_label].astype(np.int64) if v_label else None
        del verts
        for tri, labels in _faces(fh, h, face, chunk, path, f_label):
            if tri.size and (tri.min() < 0 or tri.max() >= len(xyz)):
                raise CloudError(f"{path}: a face refers to a vertex beyond the {len(xyz)} vertices")
            if labels is None:
                labels = v_labels[tri[:, 0]]
            yield from sample_triangles(xyz[tri[:, 0]], xyz[tri[:, 1]], xyz[tri[:, 2]], labels, spacing, chunk)


def _xyz(rec: np.ndarray) -> np.ndarray:
    return np.stack([rec["x"], rec["y"], rec["z"]], axis=-1).astype(np.float64)


def _records(fh, h: PlyHeader, el: Element, chunk: int, path: Path):
    """Records of element `el` (the file positioned at its start), `chunk` at a time."""
    if h.fmt == "ascii":
        dtype = np.dtype([(p[1], p[2]) for p in el.props])
        left = el.count
        while left:
            n = min(chunk, left)
            lines = [fh.readline().decode("ascii", "replace") for _ in range(n)]
            try:
                rows = np.loadtxt(lines, dtype=np.float64, ndmin=2)
            except ValueError as e:
                raise CloudError(f"{path}: bad {el.name} line in the PLY body: {e}") from None
            if rows.shape != (n, len(el.props)):
                raise CloudError(f"{path}: expected {n} {el.name} lines of {len(el.props)} values")
            out = np.empty(n, dtype)
            for i, p in enumerate(el.props):
                out[p[1]] = rows[:, i]
            left -= n
            yield out
        return
    dtype = _scalar_dtype(el, "<" if h.fmt == "binary_little_endian" else ">", path)
    left = el.count
    while left:
        n = min(chunk, left)
        buf = fh.read(n * dtype.itemsize)
        if len(buf) != n * dtype.itemsize:
            raise CloudError(f"{path} ends inside its {el.name} data (truncated)")
        left -= n
        yield np.frombuffer(buf, dtype)


def _faces(fh, h: PlyHeader, el: Element, chunk: int, path: Path, label: str | None):
    """(vertex indices int64 [n, 3], labels int64 [n] or None) of triangle faces, `chunk` at a time."""
    lists = [p for p in el.props if p[0] == "list"]
    if len(lists) != 1 or lists[0][1] not in ("vertex_indices", "vertex_index"):
        raise CloudError(f"{path}: faces need one list property vertex_indices")
    order = "<" if h.fmt == "binary_little_endian" else ">"
    fields = []
    for p in el.props:
        if p[0] == "list":
            fields += [("n", order + p[2]), ("v", order + p[3], (3,))]
        else:
            fields.append((p[1], order + p[2]))
    dtype = np.dtype(fields)
    left = el.count
    while left:
        n = min(chunk, left)
        if h.fmt == "ascii":
            lines = [fh.readline().decode("ascii", "replace").split() for _ in range(n)]
            if any(not ln or ln[0] != "3" for ln in lines):
                raise CloudError(f"{path}: only triangle meshes are read (a face has another vertex count)")
            rows = np.array(lines, dtype=np.float64)
            rec = np.empty(n, dtype)
            rec["n"], rec["v"] = 3, rows[:, 1:4]
            col = 4
            for p in el.props:
                if p[0] == "scalar":
                    rec[p[1]] = rows[:, col]
                    col += 1
        else:
            buf = fh.read(n * dtype.itemsize)
            if len(buf) != n * dtype.itemsize:
                raise CloudError(f"{path} ends inside its face data (truncated, or not all faces are triangles)")
            rec = np.frombuffer(buf, dtype)
            if (rec["n"] != 3).any():
                raise CloudError(f"{path}: only triangle meshes are read (a face has another vertex count)")
        left -= n
        yield rec["v"].astype(np.int64), (rec[label].astype(np.int64) if label else None)


def sample_triangles(a: np.ndarray, b: np.ndarray, c: np.ndarray, labels: np.ndarray, spacing: float,
                     chunk: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Points on triangles a, b, c [F, 3] on a barycentric lattice no coarser than `spacing` (its
    corners and edges included), with each triangle's label; at most about `chunk` points at a time."""
    longest = np.max(np.stack([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1),
                               np.linalg.norm(a - c, axis=1)]), axis=0)
    steps = np.maximum(1, np.ceil(longest / spacing)).astype(np.int64)
    for n in np.unique(steps):
        idx = np.flatnonzero(steps == n)
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = i + j <= n
        u, v = (i[keep] / n)[None, :, None], (j[keep] / n)[None, :, None]  # [1, P, 1]
        per = max(1, chunk // u.shape[1])
        for s in range(0, len(idx), per):
            f = idx[s:s + per]
            pts = a[f, None] + u * (b[f, None] - a[f, None]) + v * (c[f, None] - a[f, None])  # [F', P, 3]
            yield pts.reshape(-1, 3), np.repeat(labels[f], u.shape[1])


def _npz_chunks(path: Path, chunk: int):
    try:
        zf = zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile) as e:
        raise CloudError(f"cannot read {path}: {e}") from None
    with zf:
        names = {n.removesuffix(".npy") for n in zf.namelist()}
        pts = next((n for n in ("points", "xyz") if n in names), None)
        lab = next((n for n in ("labels", "label") if n in names), None)
        if pts is None or lab is None:
            raise CloudError(f"{path} needs arrays 'points' (or 'xyz') [N, 3] and 'labels' (or 'label') [N]; "
                             f"it has {sorted(names)}")
        with zf.open(pts + ".npy") as fp, zf.open(lab + ".npy") as fl:
            p_shape, p_dtype = _npy_header(fp, path, pts)
            l_shape, l_dtype = _npy_header(fl, path, lab)
            if len(p_shape) != 2 or p_shape[1] != 3 or l_shape != (p_shape[0],):
                raise CloudError(f"{path}: points must be [N, 3] and labels [N], got {p_shape} and {l_shape}")
            left = p_shape[0]
            while left:
                n = min(chunk, left)
                xyz = np.frombuffer(_read_exact(fp, n * 3 * p_dtype.itemsize, path), p_dtype).reshape(n, 3)
                labels = np.frombuffer(_read_exact(fl, n * l_dtype.itemsize, path), l_dtype)
                left -= n
                yield xyz.astype(np.float64), labels.astype(np.int64)


def _npy_header(fh, path: Path, name: str) -> tuple[tuple, np.dtype]:
    try:
        version = np.lib.format.read_magic(fh)
        read = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}.get(version)
        if read is None:
            raise ValueError(f"unsupported .npy version {version}")
        shape, fortran, dtype = read(fh)
    except ValueError as e:
        raise CloudError(f"{path}: {name} is not a .npy array: {e}") from None
    if fortran or dtype.hasobject:
        raise CloudError(f"{path}: {name} must be a C-ordered numeric array")
    return shape, dtype


def _read_exact(fh, n: int, path: Path) -> bytes:
    buf = fh.read(n)
    if len(buf) != n:
        raise CloudError(f"{path} ends early (truncated)")
    return buf
