"""Robot description files: where they live, ``package://`` resolution, and collision geometry.

The Panda comes from the PyPI package ``example-robot-data`` (a cmeel wheel that installs franka_ros'
``panda_description`` under ``<site-packages>/cmeel.prefix/share/example-robot-data/``). The paddle robot is
our own URDF (``defwam/robot/assets/panda_paddle.urdf``) that reuses the Panda arm meshes by the same
``package://example-robot-data/...`` paths.

pytorch-kinematics keeps only the first ``<visual>`` of a link and does not expose collision geometry, so
the collision elements are read here from the URDF XML.
"""

from __future__ import annotations

import functools
import os
import importlib.metadata
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ASSET_DIR = Path(__file__).resolve().parent / "assets"
PADDLE_URDF = ASSET_DIR / "panda_paddle.urdf"


@functools.lru_cache(maxsize=1)
def example_robot_data_share() -> Path:
    """``.../cmeel.prefix/share`` of the installed ``example-robot-data`` distribution (located via importlib).

    ``DEFWAM_ROBOT_DATA_SHARE`` overrides it (a folder holding ``example-robot-data/robots/panda_description``),
    for machines where only the Panda's folder is copied rather than the whole 400 MB package is installed.
    """
    override = os.environ.get("DEFWAM_ROBOT_DATA_SHARE")
    if override:
        share = Path(override)
        if not (share / "example-robot-data" / "robots" / "panda_description").is_dir():
            raise FileNotFoundError(f"DEFWAM_ROBOT_DATA_SHARE={override} has no example-robot-data/robots/panda_description")
        return share
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as exc:  # pragma: no cover - dependency missing
        raise FileNotFoundError(
            "the Python package 'example-robot-data' is not installed; it provides the Panda URDF and meshes"
        ) from exc
    for f in dist.files or []:
        parts = Path(str(f)).parts
        if "share" in parts and "example-robot-data" in parts:
            i = parts.index("share")
            share = Path(str(dist.locate_file(Path(*parts[: i + 1]))))
            if share.is_dir():
                return share
    raise FileNotFoundError("example-robot-data is installed but its cmeel.prefix/share folder was not found")


def panda_urdf_path() -> Path:
    """Path of franka_ros' ``panda.urdf`` (arm + hand + two fingers) in example-robot-data."""
    path = example_robot_data_share() / "example-robot-data" / "robots" / "panda_description" / "urdf" / "panda.urdf"
    if not path.is_file():
        raise FileNotFoundError(f"Panda URDF not found at {path}")
    return path


def panda_mesh_dir() -> Path:
    """Folder of the Panda collision STL meshes."""
    return panda_urdf_path().parent.parent / "meshes" / "collision"


def resolve_uri(uri: str, urdf_dir: Path) -> Path:
    """Resolve a URDF mesh filename: ``package://<pkg>/rest`` -> ``<share>/<pkg>/rest``, relative -> urdf_dir."""
    if uri.startswith("package://"):
        rest = uri[len("package://"):]
        path = example_robot_data_share() / rest
    elif uri.startswith("file://"):
        path = Path(uri[len("file://"):])
    else:
        path = Path(uri)
        if not path.is_absolute():
            path = urdf_dir / path
    if not path.is_file():
        raise FileNotFoundError(f"mesh {uri!r} resolved to {path}, which does not exist")
    return path


def rpy_xyz_to_matrix(rpy: tuple[float, float, float], xyz: tuple[float, float, float]) -> np.ndarray:
    """URDF origin (fixed-axis roll-pitch-yaw, i.e. R = Rz(yaw) Ry(pitch) Rx(roll)) -> (4, 4) float64."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rot = np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )
    T = np.eye(4)
    T[:3, :3] = rot
    T[:3, 3] = xyz
    return T


@dataclass
class Geometry:
    """One collision element of a link, in the link frame.

    kind: "mesh" | "box" | "cylinder" | "sphere"; origin: (4, 4) element pose in the link frame;
    params: mesh -> {"path", "scale"}, box -> {"size": (3,)}, cylinder -> {"radius", "length"},
    sphere -> {"radius"} (metres).
    """

    kind: str
    origin: np.ndarray
    params: dict

    def to_trimesh(self):
        """This element as a trimesh.Trimesh in the link frame."""
        import trimesh

        if self.kind == "mesh":
            mesh = trimesh.load(str(self.params["path"]), force="mesh")
            mesh = mesh.copy()
            mesh.apply_scale(self.params.get("scale", (1.0, 1.0, 1.0)))
        elif self.kind == "box":
            mesh = trimesh.creation.box(extents=self.params["size"])
        elif self.kind == "cylinder":
            mesh = trimesh.creation.cylinder(radius=self.params["radius"], height=self.params["length"], sections=32)
        elif self.kind == "sphere":
            mesh = trimesh.creation.icosphere(subdivisions=3, radius=self.params["radius"])
        else:  # pragma: no cover - parse_collisions only produces the kinds above
            raise ValueError(f"unknown geometry kind {self.kind!r}")
        mesh.apply_transform(self.origin)
        return mesh


def _floats(text: str | None, n: int, default: float = 0.0) -> tuple[float, ...]:
    if text is None:
        return (default,) * n
    vals = tuple(float(v) for v in text.split())
    if len(vals) != n:
        raise ValueError(f"expected {n} numbers in URDF attribute, got {text!r}")
    return vals


def _origin(elem) -> np.ndarray:
    o = elem.find("origin")
    if o is None:
        return np.eye(4)
    return rpy_xyz_to_matrix(_floats(o.get("rpy"), 3), _floats(o.get("xyz"), 3))


def parse_collisions(urdf_path: Path) -> dict[str, list[Geometry]]:
    """All ``<collision>`` elements of a URDF, per link name, with mesh paths resolved."""
    root = ET.parse(urdf_path).getroot()
    out: dict[str, list[Geometry]] = {}
    for link in root.findall("link"):
        geoms = []
        for col in link.findall("collision"):
            g = col.find("geometry")
            if g is None or len(g) == 0:
                continue
            shape = g[0]
            origin = _origin(col)
            if shape.tag == "mesh":
                params = {
                    "path": resolve_uri(shape.get("filename"), urdf_path.parent),
                    "scale": _floats(shape.get("scale"), 3, 1.0),
                }
            elif shape.tag == "box":
                params = {"size": _floats(shape.get("size"), 3)}
            elif shape.tag == "cylinder":
                params = {"radius": float(shape.get("radius")), "length": float(shape.get("length"))}
            elif shape.tag == "sphere":
                params = {"radius": float(shape.get("radius"))}
            else:
                raise ValueError(f"{urdf_path}: link {link.get('name')}: unsupported collision geometry {shape.tag!r}")
            geoms.append(Geometry(shape.tag, origin, params))
        out[link.get("name")] = geoms
    return out


def parse_mimic(urdf_path: Path) -> dict[str, tuple[str, float, float]]:
    """Mimic joints: name -> (mimicked joint, multiplier, offset). pytorch-kinematics ignores these."""
    root = ET.parse(urdf_path).getroot()
    out = {}
    for j in root.findall("joint"):
        m = j.find("mimic")
        if m is not None:
            out[j.get("name")] = (m.get("joint"), float(m.get("multiplier", 1.0)), float(m.get("offset", 0.0)))
    return out
