"""Low-poly copies of the visual meshes, for fast software rendering (``render_quality="fast"``).

Offscreen rendering through a software OpenGL driver (Mesa llvmpipe) costs in proportion to the triangles
in view, not to the image size. Almost all of a task scene's triangles are in robosuite's visual meshes of the
Panda links, the hand and the mount pedestal (several thousand faces each); the task objects are primitives.
With ``render_quality="fast"`` every *visual* mesh (a mesh geom that collides with nothing) with more faces
than a budget is swapped for a quadric-decimated copy of it:

* **Physics is unchanged.** Collision geoms keep their meshes, and so do visual meshes that some colliding geom
  shares (none in robosuite's Panda). The visual geoms of robosuite's robots and mounts sit in bodies with
  explicit inertials, so the compiled model's masses, inertias, joints and contacts are those of ``"full"``:
  stored states, experts and initial-state files mean the same thing in both qualities (tested).
* **Made once per source mesh and budget.** The copy lives in a user cache folder (`cache_dir`), named by the
  SHA-256 of the source file's bytes, the budget and `CACHE_VERSION`. A file is written to a temporary name
  and renamed into place, so workers building the same copy at once each publish a complete file (the
  decimation is deterministic: they write the same bytes). Every copy carries the digest of its own body in
  its first line; a copy whose body does not match (a truncated or corrupted file) is rebuilt.
* **Texture coordinates are dropped** by the decimation, so a mesh whose geom uses a textured material is
  kept as it is.

Decimation is done by ``fast-simplification`` (Fast-Quadric-Mesh-Simplification); mesh files are read with
``trimesh``. Both are imported only when a copy has to be built.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import atomic_write_bytes

logger = logging.getLogger(__name__)

RENDER_QUALITIES = ("fast", "full")
#: faces a visual mesh may keep in ``"fast"`` quality; larger ones are decimated to this many
DEFAULT_FACE_BUDGET = 800
#: faces a connected piece of a mesh keeps at least (a closed box has 12; see `decimate`)
MIN_PIECE_FACES = 12
#: bump when the decimation or the file format changes, so old cache entries are not reused
CACHE_VERSION = 3
_HEADER = "# viola_envs decimated mesh"
_KEEP = "keep"  # cache marker: the source is within the budget, use it as it is

_memo: dict[tuple[str, int], str | None] = {}
_memo_lock = threading.Lock()


def validate_render_quality(quality: str) -> str:
    if quality not in RENDER_QUALITIES:
        raise ValueError(
            f"unknown render_quality {quality!r}; valid: {', '.join(RENDER_QUALITIES)} "
            "('fast': decimated visual meshes, 'full': robosuite's meshes as they are)"
        )
    return quality


def cache_dir() -> Path:
    """Where decimated meshes are kept: ``$VIOLA_RL_CACHE/meshes``, else ``$XDG_CACHE_HOME/viola_rl/meshes``,
    else ``~/.cache/viola_rl/meshes``."""
    root = os.environ.get("VIOLA_RL_CACHE")
    if root:
        return Path(root).expanduser() / "meshes"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "viola_rl" / "meshes"


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _load_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n, 3) float64, faces (m, 3) int64) of a mesh file, duplicate vertices merged."""
    import trimesh

    mesh = trimesh.load(str(path), force="mesh", process=True, skip_materials=True)
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def _obj_bytes(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """A Wavefront OBJ of positions and triangles, its first line the digest of the rest."""
    lines = [f"v {x:.7g} {y:.7g} {z:.7g}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    body = ("\n".join(lines) + "\n").encode()
    return f"{_HEADER} sha256={hashlib.sha256(body).hexdigest()}\n".encode() + body


def _is_intact(path: Path) -> bool:
    try:
        data = path.read_bytes()
    except OSError:
        return False
    head, sep, body = data.partition(b"\n")
    if not sep or not head.startswith(_HEADER.encode()):
        return False
    return head.decode(errors="replace").endswith(f"sha256={hashlib.sha256(body).hexdigest()}")


def decimate(vertices: np.ndarray, faces: np.ndarray, budget: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation of a triangle mesh to about ``budget`` faces, piece by piece.

    Each connected piece gets a share of the budget in proportion to its faces, and never fewer than
    `MIN_PIECE_FACES` (or all it has): decimating a mesh of many small open pieces as one (robosuite's mount
    pedestal) collapses the small pieces first and leaves visible holes."""
    import fast_simplification
    import trimesh

    pieces = trimesh.Trimesh(vertices, faces, process=False).split(only_watertight=False)
    out_v, out_f, offset = [], [], 0
    for piece in pieces:
        v, f = np.asarray(piece.vertices, dtype=np.float64), np.asarray(piece.faces, dtype=np.int64)
        target = max(int(np.ceil(budget * len(f) / len(faces))), min(len(f), MIN_PIECE_FACES))
        if len(f) > target:
            v, f = fast_simplification.simplify(v, f.astype(np.int32), target_count=target)
            f = np.asarray(f, dtype=np.int64)
            f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
        used, inverse = np.unique(f.ravel(), return_inverse=True)
        out_v.append(np.asarray(v, dtype=np.float64)[used])
        out_f.append(inverse.reshape(-1, 3) + offset)
        offset += len(used)
    return np.concatenate(out_v), np.concatenate(out_f)


def low_poly_copy(
    source: str | Path, budget: int = DEFAULT_FACE_BUDGET, cache: Path | None = None
) -> Path | None:
    """The decimated copy of mesh file ``source`` (built on first use), or None if it has <= ``budget`` faces.

    Safe to call from several processes at once: each one that builds the copy publishes a complete file
    with an atomic rename; a corrupted copy is detected by its digest and rebuilt.
    """
    if budget < 4:
        raise ValueError(f"face budget must be >= 4, got {budget}")
    source = Path(source)
    cache = cache_dir() if cache is None else Path(cache)
    key = f"{_file_digest(source)[:32]}-f{int(budget)}-v{CACHE_VERSION}"
    out, keep = cache / f"{source.stem}-{key}.obj", cache / f"{source.stem}-{key}.{_KEEP}"
    if keep.exists():
        return None
    if out.exists():
        if _is_intact(out):
            return out
        logger.warning("decimated mesh %s is damaged (digest mismatch); rebuilding it", out)
    vertices, faces = _load_mesh(source)
    if len(faces) <= budget:
        atomic_write_bytes(keep, f"{source}\n{len(faces)} faces\n".encode())
        return None
    v, f = decimate(vertices, faces, budget)
    atomic_write_bytes(out, _obj_bytes(v, f))
    logger.debug("decimated %s: %d -> %d faces (%s)", source.name, len(faces), len(f), out)
    return out


def _cached_low_poly(source: str, budget: int) -> str | None:
    """`low_poly_copy` memoised per process (model rebuilds reuse the answer without re-hashing)."""
    key = (source, int(budget))
    with _memo_lock:
        if key in _memo and (_memo[key] is None or Path(_memo[key]).exists()):
            return _memo[key]
    result = low_poly_copy(source, budget)
    with _memo_lock:
        _memo[key] = None if result is None else str(result)
    return _memo[key]


def _collides(geom: ET.Element, defaults: dict[str, dict[str, str]]) -> bool:
    contype = geom.get("contype", defaults.get(geom.get("class", ""), {}).get("contype", "1"))
    conaffinity = geom.get("conaffinity", defaults.get(geom.get("class", ""), {}).get("conaffinity", "1"))
    return int(contype) != 0 or int(conaffinity) != 0


@dataclass
class LowPolyReport:
    """What `use_low_poly_visuals` swapped: ``{mesh name: (source file, copy)}``, and what it kept."""

    swapped: dict[str, tuple[str, str]] = field(default_factory=dict)
    kept_textured: list[str] = field(default_factory=list)
    kept_shared: list[str] = field(default_factory=list)


def use_low_poly_visuals(root: ET.Element, budget: int = DEFAULT_FACE_BUDGET) -> LowPolyReport:
    """Point every purely visual mesh asset of MJCF tree ``root`` with more than ``budget`` faces at its
    decimated copy (in place). Meshes that a colliding geom uses, and meshes drawn with a textured material,
    are left alone."""
    report = LowPolyReport()
    asset = root.find("asset")
    if asset is None:
        return report
    textured = {m.get("name") for m in asset.iter("material") if m.get("texture")}
    defaults: dict[str, dict[str, str]] = {}
    for d in root.iter("default"):
        g = d.find("geom")
        if g is not None:
            defaults[d.get("class", "main")] = dict(g.attrib)
    users: dict[str, list[ET.Element]] = {}
    for geom in root.iter("geom"):
        if geom.get("mesh"):
            users.setdefault(geom.get("mesh"), []).append(geom)
    for mesh in asset.iter("mesh"):
        name, src = mesh.get("name"), mesh.get("file")
        geoms = users.get(name, [])
        if not src or not geoms:
            continue
        if any(_collides(g, defaults) for g in geoms):
            report.kept_shared.append(name)
            continue
        if any(g.get("material") in textured for g in geoms):
            report.kept_textured.append(name)
            continue
        copy = _cached_low_poly(src, budget)
        if copy is not None:
            mesh.set("file", copy)
            report.swapped[name] = (src, copy)
    return report


def check_render_quality(
    trained: str | None, env: str, *, allow: bool = False, what: str = "the policy"
) -> None:
    """Refuse to pair ``what`` (made from frames of render quality ``trained``) with an env of quality ``env``.

    Frames of the two qualities differ slightly (decimated meshes, coarser primitives: `viola_envs.meshes`),
    and a policy is only evaluated on the images it was trained on. ``trained=None`` (unknown) passes.
    ``allow=True`` turns the refusal into a warning, for deliberate cross-quality experiments."""
    if trained is None or trained == env:
        return
    msg = (
        f"{what} was made from render_quality={trained!r} frames but the env renders {env!r}; build the env "
        f"with render_quality={trained!r} (or pass allow_render_mismatch=True to do this on purpose)"
    )
    if not allow:
        raise ValueError(msg)
    logger.warning(msg)
