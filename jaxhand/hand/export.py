"""Export a posed hand through trimesh (PLY, GLB, OBJ, STL).

trimesh is imported on the first export, not with the package: it brings ``scipy.spatial``
(~0.8 s of every command's start on a 2-core CPU, for a feature most runs do not use)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import JaxhandError
from ..files import write_bytes_atomic
from .model import skin

_FORMATS = {".ply": "ply", ".glb": "glb", ".obj": "obj", ".stl": "stl"}


def posed_trimesh(model, pose):
    """A ``trimesh.Trimesh`` of the hand at ``pose`` (world mm), via :func:`skin`."""
    import trimesh  # noqa: PLC0415 (see the module docstring)

    v = np.asarray(skin(model, np.asarray(pose, dtype=np.float32)), dtype=np.float64)
    return trimesh.Trimesh(v, model.faces, process=False)


def export_mesh(model, pose, path) -> Path:
    """Write the posed hand to ``path`` (format from the suffix: .ply/.glb/.obj/.stl),
    atomically. Returns the path."""
    path = Path(path)
    fmt = _FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise JaxhandError(f"export_mesh: {path}: unknown mesh format {path.suffix!r}; "
                           f"expected one of {sorted(_FORMATS)}")
    mesh = posed_trimesh(model, pose)
    data = mesh.export(file_type=fmt)
    if isinstance(data, str):
        data = data.encode()
    return write_bytes_atomic(path, data)
