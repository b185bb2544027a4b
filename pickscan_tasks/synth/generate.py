"""The synthetic capture generator: writes ``DIR/scan.r3d``, ``DIR/gt.zarr``, ``DIR/meshes/<name>.glb``,
``DIR/imu.csv``, ``DIR/preview.png`` and ``DIR/scene.yaml`` (the resolved scene).

World frame of every output (``.r3d`` poses, ground truth, IMU): gravity-aligned with y up, like ARKit's;
its origin is the true camera position of frame 0 and its -z axis the horizontal heading of that camera.
Everything is first built in the room frame (:mod:`pickscan_tasks.synth.scene`) and then moved rigidly.

The output folder is assembled beside ``DIR`` and moved into place only when complete, so an interrupted
run never leaves a half-written ``DIR``. Same configuration and seed, same bytes, whatever the number of
worker processes: every random draw of a frame comes from a generator seeded by ``(seed, frame)``.

Frames are rendered in chunks of ``chunk_frames`` frames (the ``gt.zarr`` chunk) by worker processes
(``spawn`` context, one ray-casting thread each); the parent process alone writes every output file, in
frame order, so each zarr chunk and the ``.r3d`` archive have exactly one writer.

Object meshes default to the YCB Object and Model Set (Calli et al. 2015, CC BY 4.0).
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable
from contextlib import closing, nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import yaml

from pickscan_tasks.synth.arm import Script, plan_script
from pickscan_tasks.synth.config import SceneConfig
from pickscan_tasks.synth.render import ARM_ID, Renderer
from pickscan_tasks.synth.scene import SceneObject, Surface, build_room, load_objects, place_objects
from pickscan_tasks.synth.sensor import RGBSensor, imu_samples, lidar_depth, vio_poses
from pickscan_tasks.synth.workers import OrderedMap
from storage.geometry import invert_rigid, scale_intrinsics
from storage.ground_truth import GroundTruthWriter
from storage.imu import write_imu_csv
from storage.mesh_io import write_glb
from storage.record3d import EncodedFrame, Record3DWriter, encode_frame
from storage.store import replace_directory

LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)
PREVIEW_MOMENTS = 8


@dataclass
class SynthResult:
    """What a generation produced.

    Attributes:
        out: the output folder.
        num_frames: T.
        static_end_frame: first frame with the arm visible.
        interactions: (M,3) ``(k, contact frame, release frame)``.
        seconds: wall time of the generation.
    """

    out: Path
    num_frames: int
    static_end_frame: int
    interactions: np.ndarray
    seconds: float

    @property
    def frames_per_second(self) -> float:
        return self.num_frames / self.seconds if self.seconds > 0 else float("inf")


def rgb_intrinsics(rgb_size: tuple[int, int]) -> np.ndarray:
    """(3,3) intrinsics of the RGB image, like an iPhone 12 Pro wide camera (portrait, ~53 x 67 deg FOV)."""
    W, H = rgb_size
    f = 725.0 * W / 720.0
    return np.array([[f, 0.0, (W - 1) / 2 + 0.0024 * W], [0.0, f, (H - 1) / 2 - 0.0013 * H], [0.0, 0.0, 1.0]])


def room_to_world(first_cam_pose: np.ndarray) -> np.ndarray:
    """(4,4) room-to-world transform: origin at the first camera, -z along its horizontal heading, y up."""
    fwd = first_cam_pose[:3, 2] * np.array([1.0, 0.0, 1.0])
    fwd /= np.linalg.norm(fwd)
    back = -fwd
    up = np.array([0.0, 1.0, 0.0])
    x = np.cross(up, back)
    world_in_room = np.eye(4)
    world_in_room[:3, :3] = np.stack([x, up, back], axis=1)
    world_in_room[:3, 3] = first_cam_pose[:3, 3]
    return invert_rigid(world_in_room)


def _frame_rng(seed: int, stream: int, frame: int) -> np.random.Generator:
    return np.random.default_rng([seed, stream, frame])


def _colourise_depth(depth: np.ndarray, lo: float = 0.2, hi: float = 2.5) -> np.ndarray:
    d = np.clip((np.nan_to_num(depth, nan=hi) - lo) / (hi - lo), 0, 1)
    img = cv2.applyColorMap((255 * (1 - d)).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    img[~np.isfinite(depth)] = 0
    return img


def _colourise_instance(inst: np.ndarray) -> np.ndarray:
    palette = np.array([[60, 60, 60], [230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48], [145, 30, 180], [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212], [0, 128, 128], [170, 110, 40]], np.uint8)
    out = palette[np.where(inst == ARM_ID, 0, inst) % len(palette)]
    out[inst == 0] = (40, 40, 40)
    out[inst == ARM_ID] = (255, 255, 255)
    return out


def contact_sheet(frames: list[tuple[int, float, np.ndarray, np.ndarray, np.ndarray]], tile: tuple[int, int]) -> np.ndarray:
    """RGB, depth and instance rows for a few moments: (frame, time, rgb, depth, instance) -> uint8 image."""
    tw, th = tile
    cols = []
    for f, t, rgb, depth, inst in frames:
        a = cv2.resize(rgb, (tw, th), interpolation=cv2.INTER_AREA)
        b = cv2.resize(_colourise_depth(depth), (tw, th), interpolation=cv2.INTER_NEAREST)
        c = cv2.resize(_colourise_instance(inst), (tw, th), interpolation=cv2.INTER_NEAREST)
        col = np.concatenate([a, b, c], axis=0)
        cv2.putText(col, f"#{f}  {t:.1f}s", (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        cols.append(np.pad(col, ((0, 0), (0, 3), (0, 0)), constant_values=255))
    return np.concatenate(cols, axis=1)


def _preview_frames(T: int, static_end: int, interactions: list[tuple[int, int]]) -> list[int]:
    picks = [int(static_end * 0.1), int(static_end * 0.7)]
    for c, r in interactions[:2]:
        picks += [max(c - 3, 0), c + (r - c) // 3, c + 2 * (r - c) // 3]
    picks += [T - 1]
    picks = sorted({min(max(p, 0), T - 1) for p in picks})
    if len(picks) < PREVIEW_MOMENTS:
        extra = [int(x) for x in np.linspace(0, T - 1, PREVIEW_MOMENTS + 2)[1:-1]]
        for e in extra:
            if len(picks) >= PREVIEW_MOMENTS:
                break
            if e not in picks:
                picks.append(e)
    return sorted(picks)[:PREVIEW_MOMENTS]


#: Below this many rays in all (frames x render-grid pixels), starting worker processes costs more than it saves.
SMALL_JOB_RAYS = 30_000_000


def default_workers(rays: float = float("inf")) -> int:
    """Worker processes used by default: one per available core, at most 8; 1 (render in this process)
    for a job of fewer than :data:`SMALL_JOB_RAYS` rays."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return 1 if rays < SMALL_JOB_RAYS else max(1, min(8, n))


def generate(cfg: SceneConfig, out: Path, progress: Callable[[int, int], None] | None = None, workers: int | None = None) -> SynthResult:
    """Generate the capture of ``cfg`` into the folder ``out`` (replaced if it exists).

    Args:
        cfg: the scene.
        out: output folder.
        progress: called as ``progress(frames_done, total)`` after each chunk.
        workers: rendering processes (default :func:`default_workers`; 1 renders in this process). The
            output does not depend on it.
    """
    start_wall = time.perf_counter()
    out = Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        result = _generate_into(cfg, tmp, progress, workers)
        replace_directory(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    result.out = out
    result.seconds = time.perf_counter() - start_wall
    return result


# ---------------------------------------------------------------------------------------------- frame rendering
@dataclass
class _RenderJob:
    """Everything needed to render and sense any frame of one capture (sent once to each worker)."""

    cfg: SceneConfig
    K: np.ndarray
    room: list[Surface]
    objects: list[SceneObject]
    script: Script
    cams_room: np.ndarray
    times: np.ndarray
    bank_seed: np.random.SeedSequence
    preview_idx: frozenset[int] = field(default_factory=frozenset)


@dataclass
class _Chunk:
    """Rendered frames ``start .. start+n-1``: encoded ``.r3d`` entries, ground truth and preview tiles."""

    start: int
    frames: list[EncodedFrame]
    depth_gt: np.ndarray  # (n,h,w) float32
    instance: np.ndarray  # (n,h,w) uint8
    arm_visible: np.ndarray  # (n,) bool
    preview: list[tuple[int, float, np.ndarray, np.ndarray, np.ndarray]]


class _FrameRenderer:
    """Renders chunks of frames of one job (in a worker process or in the caller's)."""

    def __init__(self, job: _RenderJob, threads: int) -> None:
        cfg = job.cfg
        self.job = job
        self.renderer = Renderer(cfg, job.K, job.room, job.objects, threads=threads)
        dw, dh = cfg.depth_size
        self.rgb_sensor = RGBSensor((self.renderer.Wr, self.renderer.Hr), (dw, dh), tuple(cfg.rgb_size), cfg.render_scale, np.random.default_rng(job.bank_seed))

    def chunk(self, c0: int, c1: int) -> _Chunk:
        job, cfg, s = self.job, self.job.cfg, self.job.cfg.render_scale
        script, times = job.script, job.times
        n = c1 - c0
        dw, dh = cfg.depth_size
        Kn = len(job.objects)
        obj_room = np.stack([script.object_poses(k, times[c0:c1]) for k in range(Kn)]) if Kn else np.zeros((0, n, 4, 4))
        res = _Chunk(start=c0, frames=[], depth_gt=np.empty((n, dh, dw), np.float32), instance=np.empty((n, dh, dw), np.uint8), arm_visible=np.zeros(n, bool), preview=[])
        for j in range(n):
            f = c0 + j
            t = times[f]
            held_it = script.held(t)
            held = held_it.k if held_it is not None else None
            arm = script.arm(t, job.cams_room[f])
            frame = self.renderer.render(job.cams_room[f], obj_room[:, j], held, arm)
            z = frame.t[::s, ::s]
            z = np.where(np.isfinite(z), z, np.nan).astype(np.float32)
            inst = np.ascontiguousarray(frame.instance[::s, ::s])
            res.depth_gt[j] = z
            res.instance[j] = inst
            res.arm_visible[j] = bool((inst == ARM_ID).any())
            alb = frame.albedo[::s, ::s]
            lum = alb[..., 0] * LUMA[0] + alb[..., 1] * LUMA[1] + alb[..., 2] * LUMA[2]
            rng_f = _frame_rng(cfg.seed, 7, f)
            depth, conf = lidar_depth(z, lum, frame.cos_incidence[::s, ::s], frame.shiny[::s, ::s], rng_f, cfg.depth_noise)
            rgb = self.rgb_sensor(frame.radiance, rng_f)
            res.frames.append(encode_frame(rgb, depth, conf, cfg.jpeg_quality))
            if f in job.preview_idx:
                res.preview.append((f, float(t), rgb, depth, inst))
        return res


def _worker_init(job: _RenderJob) -> _FrameRenderer:
    cv2.setNumThreads(1)
    return _FrameRenderer(job, threads=1)


def _worker_chunk(state: _FrameRenderer, span: tuple[int, int]) -> _Chunk:
    return state.chunk(*span)


def _render_only(o: SceneObject) -> SceneObject:
    """A copy of ``o`` without the full-size texture (only the exported mesh needs it), to send to workers."""
    return replace(o, mesh=replace(o.mesh, texture=None))


def _generate_into(cfg: SceneConfig, tmp: Path, progress, workers: int | None) -> SynthResult:
    if workers is None:
        # the frame count is known only after planning; the scene's nominal length is a good guess
        frames = cfg.max_frames if cfg.max_frames is not None else (cfg.static_s + 12.0 * len(cfg.handled) + 1.0) * cfg.fps
        dw, dh = cfg.depth_size
        workers = default_workers(frames * dw * dh * cfg.render_scale**2)
    workers = max(1, int(workers))
    if cfg.max_frames is not None:
        workers = min(workers, -(-cfg.max_frames // cfg.chunk_frames))
    # the workers start first: they boot while this process plans the capture and writes the meshes
    pool = OrderedMap(_worker_init, _worker_chunk, workers) if workers > 1 else None
    with closing(pool) if pool is not None else nullcontext():
        return _generate_with(cfg, tmp, progress, pool)


#: The capture's random streams, spawned from ``cfg.seed``: placement, room, handling plan, VIO, IMU, sensor bank.
_STREAMS = 6


def _plan(cfg: SceneConfig, seeds: list[np.random.SeedSequence]) -> tuple[list[SceneObject], Script, int]:
    """The scene's objects placed on the table, its handling script and its frame count T (the script's
    duration at ``cfg.fps``, capped by ``cfg.max_frames``). Each uses its own stream of ``seeds``, so planning
    alone gives what a full generation plans."""
    objs = load_objects(cfg)
    place_objects(cfg, objs, np.random.default_rng(seeds[0]))
    script = plan_script(cfg, objs, np.random.default_rng(seeds[2]))
    T = int(np.floor(script.duration * float(cfg.fps))) + 1
    return objs, script, T if cfg.max_frames is None else min(T, cfg.max_frames)


def planned_frames(cfg: SceneConfig) -> int:
    """The number of frames :func:`generate` writes for ``cfg``, without rendering (loads the object meshes
    and plans the handling: about a second)."""
    return _plan(cfg, np.random.SeedSequence(cfg.seed).spawn(_STREAMS))[2]


def _generate_with(cfg: SceneConfig, tmp: Path, progress, pool: OrderedMap | None) -> SynthResult:
    seeds = np.random.SeedSequence(cfg.seed).spawn(_STREAMS)
    objs, script, T = _plan(cfg, seeds)
    room = build_room(cfg, np.random.default_rng(seeds[1]))
    rng_vio, rng_imu = np.random.default_rng(seeds[3]), np.random.default_rng(seeds[4])
    fps = float(cfg.fps)
    times = np.arange(T) / fps
    W, H = cfg.rgb_size
    dw, dh = cfg.depth_size
    K_rgb = rgb_intrinsics(cfg.rgb_size)
    K = scale_intrinsics(K_rgb, dw / W, dh / H)
    cams_room = script.camera(times)
    world = room_to_world(cams_room[0])
    cams_world = world @ cams_room
    vio = vio_poses(cams_world, fps, rng_vio, cfg.vio_drift)
    names = [o.name for o in objs]
    Kn = len(objs)

    inter_frames = []
    for it in script.interactions:
        c = int(np.ceil(it.t_contact * fps - 1e-9))
        r = int(np.ceil(it.t_release * fps - 1e-9))
        if c < T:
            inter_frames.append((it.k, c, min(r, T - 1)))
    static_guess = int(np.ceil(cfg.static_s * fps))
    preview_idx = frozenset(_preview_frames(T, min(static_guess + int(fps), T), [(c, r) for _, c, r in inter_frames]))
    preview: list = []
    job = _RenderJob(cfg=cfg, K=K, room=room, objects=[_render_only(o) for o in objs], script=script, cams_room=cams_room, times=times, bank_seed=seeds[5], preview_idx=preview_idx)
    chunks = [(c0, min(c0 + cfg.chunk_frames, T)) for c0 in range(0, T, cfg.chunk_frames)]
    (tmp / "meshes").mkdir()
    for o in objs:
        write_glb(tmp / "meshes" / f"{o.name}.glb", o.mesh)
    with open(tmp / "scene.yaml", "w", encoding="utf-8") as fh:
        yaml.safe_dump(cfg.model_dump(mode="json"), fh, sort_keys=False)
    gt = GroundTruthWriter(tmp / "gt.zarr", num_frames=T, height=dh, width=dw, object_names=names, chunk_frames=cfg.chunk_frames, fps=fps, K=K, attrs={"rgb_K": K_rgb.tolist(), "rgb_size": list(cfg.rgb_size), "depth_size": list(cfg.depth_size), "seed": cfg.seed})
    if pool is not None:
        rendered = pool.start(job, chunks)
    else:
        local = _FrameRenderer(job, threads=0)
        rendered = (local.chunk(c0, c1) for c0, c1 in chunks)
    arm_first = T
    with Record3DWriter(tmp / "scan.r3d", K_rgb, (W, H), (dw, dh), fps, jpeg_quality=cfg.jpeg_quality) as writer:
        for res in rendered:
            c0 = res.start
            c1 = c0 + len(res.frames)
            for j, enc in enumerate(res.frames):
                writer.add_encoded_frame(enc, vio[c0 + j], float(times[c0 + j]))
            seen = np.flatnonzero(res.arm_visible)
            if arm_first == T and len(seen):
                arm_first = c0 + int(seen[0])
            preview += res.preview
            obj_room = np.stack([script.object_poses(k, times[c0:c1]) for k in range(Kn)]) if Kn else np.zeros((0, c1 - c0, 4, 4))
            gt.write_frames(c0, depth=res.depth_gt, instance=res.instance, camera_poses=cams_world[c0:c1], object_poses=world[None, None] @ obj_room)
            del res
            if progress is not None:
                progress(c1, T)
    inter = np.array(inter_frames, dtype=np.int64).reshape(-1, 3)
    write_imu_csv(tmp / "imu.csv", imu_samples(lambda tt: world @ script.camera(tt), T / fps, rng_imu))
    sheet = contact_sheet(sorted(preview, key=lambda x: x[0]), (dw * 2 if dw < 150 else dw, dh * 2 if dw < 150 else dh))
    cv2.imwrite(str(tmp / "preview.png"), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    gt.finish(interactions=inter, static_end_frame=arm_first, attrs={"static_s": cfg.static_s, "duration_s": T / fps})
    return SynthResult(out=tmp, num_frames=T, static_end_frame=arm_first, interactions=inter, seconds=0.0)
