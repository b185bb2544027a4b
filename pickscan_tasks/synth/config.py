"""The scene description of a synthetic capture, and the built-in presets.

A scene file is YAML; relative paths in it are relative to the file. Every key has a default except
``table_objects``. Example::

    seed: 7
    fps: 30
    static_s: 12                       # static scanning phase, seconds
    objects_dir: ../shared/data/ycb    # any folder of .glb/.obj/.ply meshes; names = file stems
    table_objects: [003_cracker_box, 025_mug, 011_banana, 061_foam_brick]
    handled: [025_mug, 011_banana]     # picked up in this order
    layout: random                     # random | grid | cluster
    put_down: elsewhere                # same | elsewhere
    depth_noise: 1.0                   # multiplier on the default sensor noise model
    vio_drift: 1.0                     # multiplier on the default odometry drift
    arm: {skin_rgb: [224, 172, 140], sleeve_rgb: [40, 60, 120]}

Object names starting with ``toy_brick`` (for example ``toy_brick_2x4_red``) that are not files in
``objects_dir`` are built procedurally (see :mod:`pickscan_tasks.synth.scene`).

The default objects folder is the YCB Object and Model Set (Calli et al. 2015, CC BY 4.0) in the shared
data folder beside the repository (``../shared/data/ycb``); it is referenced, never copied.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from scipy.spatial.transform import Rotation

from storage.errors import ScanInputError
from storage.mesh_io import MESH_SUFFIXES

REPO_ROOT = Path(__file__).resolve().parents[2]
#: YCB scans (CC BY 4.0) in the shared data folder beside the repository.
DEFAULT_OBJECTS_DIR = (REPO_ROOT.parent / "shared" / "data" / "ycb").resolve()

BRICK_NAME = re.compile(r"^toy_brick_(\d)x(\d)_([a-z]+)$")
BRICK_COLOURS = {
    "red": (200, 30, 35),
    "blue": (20, 80, 190),
    "yellow": (245, 200, 20),
    "green": (30, 150, 60),
    "white": (235, 235, 230),
    "orange": (240, 120, 20),
    "black": (30, 30, 32),
    "lime": (150, 200, 40),
}


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)


class ArmConfig(_Model):
    """Appearance of the rendered right arm."""

    skin_rgb: tuple[int, int, int] = (224, 172, 140)
    """Skin colour of the hand and wrist, sRGB 0-255."""

    sleeve_rgb: tuple[int, int, int] = (40, 60, 120)
    """Colour of the sleeve covering the forearm and upper arm, sRGB 0-255."""


class SceneConfig(_Model):
    """Everything that defines one synthetic capture. Times in seconds, lengths in metres, angles in degrees."""

    seed: int = 0
    """Seed of every random choice (placement, motion details, noise); same seed, same bytes."""

    fps: float = Field(30.0, gt=0, le=120)
    """Frame rate of the capture."""

    static_s: float = Field(12.0, ge=1.0, le=600)
    """Duration of the static scanning phase before the arm appears."""

    objects_dir: Path = DEFAULT_OBJECTS_DIR
    """Folder of meshes (.glb/.gltf/.obj/.ply/.stl/.off, metres); object names are the file stems."""

    table_objects: list[str] = Field(min_length=1, max_length=30)
    """Objects on the table; instance id k+1 in the ground truth is ``table_objects[k]``. Names are unique."""

    handled: list[str] = []
    """Objects picked up, turned and put down, in this order; a name may repeat (handled twice)."""

    layout: Literal["random", "grid", "cluster"] = "random"
    """``random``: scattered with gaps; ``grid``: a tight touching grid (the toy-brick case); ``cluster``: packed touching heap."""

    put_down: Literal["same", "elsewhere"] = "elsewhere"
    """Where a handled object is put down: at its old pose, or at a free spot at least ``min_move_m`` away."""

    depth_noise: float = Field(1.0, ge=0, le=10)
    """Multiplier on the default depth noise model (sigma = 2 mm + 0.5 % of depth); 0 = noiseless depth values."""

    vio_drift: float = Field(1.0, ge=0, le=20)
    """Multiplier on the default odometry error (random walk ~1 cm and ~0.5 deg per minute, plus jitter)."""

    arm: ArmConfig = ArmConfig()
    """Arm appearance."""

    mesh_up: Literal["+x", "-x", "+y", "-y", "+z", "-z"] = "+z"
    """Axis of the mesh files that points up when an object stands as in use (the YCB scans: ``+z``; glTF's
    own convention would be ``+y``). Objects rest in the stable pose closest to it."""

    shiny: list[str] | None = None
    """Objects with a shiny surface (LiDAR dropouts, specular highlights). Default: names containing ``can``."""

    rgb_size: tuple[int, int] = (720, 960)
    """RGB (width, height) in pixels, portrait like Record3D's 720x960 export."""

    depth_size: tuple[int, int] = (192, 256)
    """Depth (width, height) in pixels, the iPhone LiDAR's 192x256 portrait."""

    render_scale: int = Field(2, ge=1, le=4)
    """RGB is ray-cast at ``render_scale`` x the depth resolution and resampled to ``rgb_size``."""

    jpeg_quality: int = Field(90, ge=30, le=100)
    """JPEG quality of the RGB frames in the ``.r3d``."""

    max_speed: float = Field(0.3, gt=0, le=0.4)
    """Peak linear speed of the hand and held object, m/s (at most 0.4)."""

    max_angular_speed: float = Field(90.0, gt=0, le=120)
    """Peak angular speed of the held object, deg/s (at most 120)."""

    lift_m: float = Field(0.2, ge=0.15, le=0.4)
    """How high a handled object is lifted above its resting place."""

    min_move_m: float = Field(0.12, ge=0.1, le=0.5)
    """Smallest distance between pick-up and put-down places when ``put_down`` is ``elsewhere``."""

    turns: list[tuple[Literal["yaw", "tilt"], float]] = [("yaw", 90), ("yaw", 90), ("tilt", 90), ("tilt", -90), ("tilt", -90), ("tilt", 90), ("yaw", 90)]
    """Turning of a held object: steps about the vertical (``yaw``) or the camera's horizontal axis (``tilt``).
    At least 270 deg in total over both axes, each step at most 120 deg, tilts summing to 0 (so the object
    is put down in a stable pose)."""

    sweep_deg: float = Field(90.0, ge=60, le=300)
    """Azimuth covered by the camera around the table during the static phase."""

    table_size: tuple[float, float] = (1.2, 0.8)
    """Table top (width along x, depth along z)."""

    chunk_frames: int = Field(32, ge=1, le=1024)
    """Frames per zarr chunk in ``gt.zarr``."""

    max_frames: int | None = Field(None, ge=1)
    """Stop after this many frames (a shortened capture, for quick runs and benchmarks)."""

    @model_validator(mode="after")
    def _check(self) -> SceneConfig:
        if len(set(self.table_objects)) != len(self.table_objects):
            raise ValueError("table_objects must not repeat a name")
        missing = [h for h in self.handled if h not in self.table_objects]
        if missing:
            raise ValueError(f"handled object {missing[0]!r} is not in table_objects")
        for name in self.shiny or []:
            if name not in self.table_objects:
                raise ValueError(f"shiny object {name!r} is not in table_objects")
        if self.handled:
            total = sum(abs(d) for _, d in self.turns)
            axes = {a for a, d in self.turns if d != 0}
            if total < 270 or len(axes) < 2:
                raise ValueError("turns must add up to at least 270 deg and use both yaw and tilt")
            if any(abs(d) > 120 for _, d in self.turns):
                raise ValueError("each turn step must be at most 120 deg")
            net = Rotation.identity()
            for axis, deg in self.turns:
                vec = np.array([0.0, 1.0, 0.0]) if axis == "yaw" else np.array([1.0, 0.0, 0.0])
                net = Rotation.from_rotvec(np.radians(deg) * vec) * net
            if np.linalg.norm(net.apply([0.0, 1.0, 0.0]) - [0.0, 1.0, 0.0]) > 1e-6:
                raise ValueError("turns must leave the object upright (tilts must cancel) so that it can be put down")
        w, h = self.rgb_size
        dw, dh = self.depth_size
        if w < dw or h < dh:
            raise ValueError("rgb_size must be at least depth_size")
        return self

    def mesh_up_vector(self) -> np.ndarray:
        """(3,) unit vector of :attr:`mesh_up` in the mesh frame."""
        v = np.zeros(3)
        v["xyz".index(self.mesh_up[1])] = 1.0 if self.mesh_up[0] == "+" else -1.0
        return v

    def is_shiny(self, name: str) -> bool:
        """Whether ``name`` has a shiny (specular) surface."""
        if self.shiny is None:
            return "can" in name
        return name in self.shiny

    def mesh_source(self, name: str) -> Path | None:
        """The mesh file of ``name`` in ``objects_dir``, or ``None`` for a procedural toy brick."""
        for suffix in MESH_SUFFIXES:
            p = Path(self.objects_dir) / f"{name}{suffix}"
            if p.is_file():
                return p
        return None

    def check_objects(self, where: str | Path) -> None:
        """Raise :class:`ScanInputError` naming ``where`` if an object has neither a mesh file nor a brick name."""
        for name in self.table_objects:
            if self.mesh_source(name) is None and not BRICK_NAME.match(name):
                raise ScanInputError(where, f"object {name!r} has no mesh file in {self.objects_dir} (looked for {', '.join(MESH_SUFFIXES)})")
            m = BRICK_NAME.match(name)
            if m and self.mesh_source(name) is None and m.group(3) not in BRICK_COLOURS:
                raise ScanInputError(where, f"toy brick colour {m.group(3)!r} is not one of {', '.join(BRICK_COLOURS)}")


def _one_line(exc: ValidationError) -> str:
    first = exc.errors()[0]
    loc = ".".join(str(p) for p in first["loc"]) or "scene"
    return f"{loc}: {first['msg']}"


def load_scene(path: Path, **overrides) -> SceneConfig:
    """Read a scene YAML file; relative ``objects_dir`` is resolved against the file's folder.

    Raises:
        ScanInputError: the file is missing, not YAML, not a mapping, fails validation, or names a missing mesh.
    """
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScanInputError(path, "scene file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScanInputError(path, f"cannot read scene file ({exc})") from None
    except yaml.YAMLError as exc:
        raise ScanInputError(path, f"not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise ScanInputError(path, "a scene file must be a YAML mapping of keys to values")
    if "objects_dir" in data and data["objects_dir"] is not None:
        d = Path(str(data["objects_dir"])).expanduser()
        data["objects_dir"] = d if d.is_absolute() else (path.parent / d).resolve()
    data.update({k: v for k, v in overrides.items() if v is not None})
    try:
        cfg = SceneConfig.model_validate(data)
    except ValidationError as exc:
        raise ScanInputError(path, _one_line(exc)) from None
    if not Path(cfg.objects_dir).is_dir():
        raise ScanInputError(path, f"objects_dir {cfg.objects_dir} is not a folder")
    cfg.check_objects(path)
    return cfg


_PAPER_TURNS = SceneConfig.model_fields["turns"].default

#: Built-in scenes. Paper-like ones: 4-5 objects, 3 handled, 60-90 s at 60 fps, 10-30 s static phase.
PRESETS: dict[str, dict] = {
    "paper-1": dict(
        seed=1, fps=60, static_s=10,
        table_objects=["003_cracker_box", "025_mug", "011_banana", "061_foam_brick", "006_mustard_bottle"],
        handled=["025_mug", "006_mustard_bottle", "061_foam_brick"], layout="random", put_down="elsewhere",
    ),
    "paper-2": dict(
        seed=2, fps=60, static_s=14,
        table_objects=["004_sugar_box", "005_tomato_soup_can", "024_bowl", "037_scissors", "010_potted_meat_can"],
        handled=["005_tomato_soup_can", "024_bowl", "004_sugar_box"], layout="random", put_down="same",
        turns=[("yaw", 90), ("tilt", 90), ("tilt", -90), ("tilt", -90), ("tilt", 90)],
    ),
    "paper-3": dict(
        seed=3, fps=60, static_s=18,
        table_objects=["002_master_chef_can", "008_pudding_box", "007_tuna_fish_can", "011_banana"],
        handled=["008_pudding_box", "011_banana", "007_tuna_fish_can"], layout="random", put_down="elsewhere",
        turns=[("yaw", 90), ("tilt", 90), ("tilt", -90), ("tilt", -90), ("tilt", 90), ("yaw", 90)],
    ),
    "lego-grid": dict(
        seed=4, fps=30, static_s=12,
        table_objects=[
            "toy_brick_2x4_red", "toy_brick_2x4_blue", "toy_brick_2x2_yellow", "toy_brick_2x4_green",
            "toy_brick_2x2_white", "toy_brick_2x4_orange", "toy_brick_2x2_blue", "toy_brick_2x4_yellow",
            "toy_brick_2x2_red",
        ],
        handled=["toy_brick_2x4_blue", "toy_brick_2x2_white"], layout="grid", put_down="elsewhere",
    ),
    "clutter": dict(
        seed=5, fps=30, static_s=12,
        table_objects=["003_cracker_box", "004_sugar_box", "025_mug", "024_bowl", "005_tomato_soup_can", "011_banana", "061_foam_brick"],
        handled=["025_mug", "061_foam_brick"], layout="cluster", put_down="elsewhere",
    ),
    "fast": dict(
        seed=6, fps=60, static_s=10,
        table_objects=["006_mustard_bottle", "025_mug", "037_scissors", "010_potted_meat_can"],
        handled=["006_mustard_bottle", "025_mug"], layout="random", put_down="elsewhere",
        max_speed=0.4, max_angular_speed=120,
    ),
    "twice": dict(
        seed=8, fps=30, static_s=10,
        table_objects=["025_mug", "061_foam_brick", "004_sugar_box", "011_banana"],
        handled=["025_mug", "061_foam_brick", "025_mug"], layout="random", put_down="elsewhere",
    ),
    "tiny": dict(
        seed=9, fps=10, static_s=2.5,
        table_objects=["025_mug", "061_foam_brick", "011_banana"],
        handled=["061_foam_brick"], layout="random", put_down="elsewhere",
        rgb_size=(360, 480), depth_size=(96, 128), max_speed=0.4, max_angular_speed=120,
        turns=[("yaw", 90), ("tilt", 90), ("tilt", -90)], sweep_deg=60, chunk_frames=16,
    ),
}


def preset(name: str, **overrides) -> SceneConfig:
    """The built-in scene ``name`` (see :data:`PRESETS`), with optional field overrides (``None`` = keep)."""
    if name not in PRESETS:
        raise ScanInputError(f"preset {name!r}", f"unknown preset; choose one of {', '.join(PRESETS)}")
    data = {**PRESETS[name], **{k: v for k, v in overrides.items() if v is not None}}
    try:
        cfg = SceneConfig.model_validate(data)
    except ValidationError as exc:
        raise ScanInputError(f"preset {name!r}", _one_line(exc)) from None
    cfg.check_objects(f"preset {name!r}")
    return cfg
